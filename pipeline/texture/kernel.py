"""The per-view sampling kernel: every texel against one calibrated view.

For each texel (its point and normal in the product frame) the kernel decides whether the view
sees it and how well, and keeps the view among the texel's best few:

- facing: the cosine between the normal and the line of sight is at least ``min_cos``;
- visible: every pixel of its bilinear footprint shows the model no nearer than the texel's
  own depth less the tolerance (the model's depth rendered in this view: a texel on the far
  side, or behind another part, is not coloured);
- on the product: its footprint lies inside the product's mask and the model's outline, the
  weight falling to 0 at their edges (distance ``edge``, px);
- weight: cosine x (focal / depth)^2 (the texel's area in pixels) x the edge term x the
  sharpness term (``sharp``: 1 + the local gradient magnitude, scaled);
- colour: the linear image at the texel (bilinear), kept with what the known lights make of
  it (``lighting``; glTF's metallic-roughness model for a dielectric, as the simulated rig
  renders it): the diffuse shading, per light ``radiance * n.l * (1 - F) * 0.96 / pi`` with F
  the Schlick term of the half vector (F0 0.04), and the specular reflection
  ``radiance * n.l * F G D / (4 n.l n.v)`` (Smith G, GGX D) at each roughness of ``rough``:
  the colour is ``albedo * diffuse + specular``, the roughness found later
  (`pipeline.texture.specular`).

Compiled with numba (cached beside this file) to run without the interpreter lock, so that the
next view is prepared beside it; one thread (numba's own threads only spin on a machine whose two
cores are busy). Each texel's top-K arrays are kept sorted by weight, best first.
"""
from __future__ import annotations

import numpy as np
from numba import njit

#: Diffuse albedo factor of a dielectric in the metallic-roughness model: c_diff = 0.96 base.
DIFFUSE_FACTOR = 0.96
#: Shading below this (in the lights' units) leaves a texel too dark to read its colour from.
MIN_SHADING = 0.02


@njit(cache=True, fastmath=True, error_model="numpy")
def _bilinear3(img, u, v):
    iu = int(np.floor(u))
    iv = int(np.floor(v))
    fu = u - iu
    fv = v - iv
    a, b, c, d = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
    out0 = a * img[iv, iu, 0] + b * img[iv, iu + 1, 0] + c * img[iv + 1, iu, 0] + d * img[iv + 1, iu + 1, 0]
    out1 = a * img[iv, iu, 1] + b * img[iv, iu + 1, 1] + c * img[iv + 1, iu, 1] + d * img[iv + 1, iu + 1, 1]
    out2 = a * img[iv, iu, 2] + b * img[iv, iu + 1, 2] + c * img[iv + 1, iu, 2] + d * img[iv + 1, iu + 1, 2]
    return out0, out1, out2


@njit(cache=True, fastmath=True, error_model="numpy")
def _project(P, Rm, tm, K, dist):
    """(u, v, z) of product-frame point P through the OpenCV camera (z <= 0: behind)."""
    x = Rm[0, 0] * P[0] + Rm[0, 1] * P[1] + Rm[0, 2] * P[2] + tm[0]
    y = Rm[1, 0] * P[0] + Rm[1, 1] * P[1] + Rm[1, 2] * P[2] + tm[1]
    z = Rm[2, 0] * P[0] + Rm[2, 1] * P[1] + Rm[2, 2] * P[2] + tm[2]
    if z <= 1e-6:
        return 0.0, 0.0, -1.0
    x /= z
    y /= z
    if dist[0] == 0.0 and dist[1] == 0.0 and dist[2] == 0.0 and dist[3] == 0.0 and dist[4] == 0.0:
        return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2], z
    r2 = x * x + y * y
    radial = 1 + r2 * (dist[0] + r2 * (dist[1] + r2 * dist[4]))
    xd = x * radial + 2 * dist[2] * x * y + dist[3] * (r2 + 2 * x * x)
    yd = y * radial + dist[2] * (r2 + 2 * y * y) + 2 * dist[3] * x * y
    return K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2], z


@njit(cache=True, fastmath=True, error_model="numpy")
def _shading(n, v0, v1, v2, ldir, lrad):
    """The diffuse shading (RGB) at unit normal n seen along the unit vector (v0, v1, v2)."""
    s0 = s1 = s2 = 0.0
    for k in range(ldir.shape[0]):
        nl = n[0] * ldir[k, 0] + n[1] * ldir[k, 1] + n[2] * ldir[k, 2]
        nl = min(max(nl, 0.001), 1.0)
        h0, h1, h2 = ldir[k, 0] + v0, ldir[k, 1] + v1, ldir[k, 2] + v2
        hn = np.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        vh = 0.0 if hn < 1e-12 else min(max((v0 * h0 + v1 * h1 + v2 * h2) / hn, 0.0), 1.0)
        x = 1.0 - vh
        F = 0.04 + 0.96 * x * x * x * x * x
        s = nl * (1.0 - F) * DIFFUSE_FACTOR / np.pi
        s0 += lrad[k, 0] * s
        s1 += lrad[k, 1] * s
        s2 += lrad[k, 2] * s
    return s0, s1, s2


@njit(cache=True, fastmath=True, error_model="numpy")
def _specular(out, n, v0, v1, v2, ldir, lrad, rough):
    """The specular reflection (mean of RGB) at unit normal n seen along (v0, v1, v2), at each
    roughness of ``rough``, into ``out``."""
    for r in range(rough.shape[0]):
        out[r] = 0.0
    nv = min(max(abs(n[0] * v0 + n[1] * v1 + n[2] * v2), 0.001), 1.0)
    for k in range(ldir.shape[0]):
        nl = min(max(n[0] * ldir[k, 0] + n[1] * ldir[k, 1] + n[2] * ldir[k, 2], 0.001), 1.0)
        h0, h1, h2 = ldir[k, 0] + v0, ldir[k, 1] + v1, ldir[k, 2] + v2
        hn = np.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
        if hn < 1e-12:
            continue
        nh = min(max((n[0] * h0 + n[1] * h1 + n[2] * h2) / hn, 0.0), 1.0)
        x = 1.0 - min(max((v0 * h0 + v1 * h1 + v2 * h2) / hn, 0.0), 1.0)
        F = 0.04 + 0.96 * x * x * x * x * x
        radiance = (lrad[k, 0] + lrad[k, 1] + lrad[k, 2]) / 3.0
        for r in range(rough.shape[0]):
            ro = max(rough[r], 0.04)
            kk = (ro + 1.0) * (ro + 1.0) / 8.0
            G = nv / (nv * (1.0 - kk) + kk) * nl / (nl * (1.0 - kk) + kk)
            a2 = ro * ro * ro * ro
            den = nh * nh * (a2 - 1.0) + 1.0
            D = a2 / (np.pi * den * den)
            out[r] += radiance * nl * F * G * D / (4.0 * nl * nv + 0.001)


@njit(cache=True, fastmath=True, error_model="numpy")
def _keep(i, w, view, topw, topv, topc, tops, topp):
    """Make room for a sample in texel i's top-K (sorted by weight, best first); its slot."""
    j = topw.shape[1] - 1
    while j > 0 and topw[i, j - 1] < w:
        topw[i, j] = topw[i, j - 1]
        topv[i, j] = topv[i, j - 1]
        for c in range(3):
            topc[i, j, c] = topc[i, j - 1, c]
            tops[i, j, c] = tops[i, j - 1, c]
        for r in range(topp.shape[2]):
            topp[i, j, r] = topp[i, j - 1, r]
        j -= 1
    topw[i, j] = w
    topv[i, j] = view
    return j


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def sample_view(texels, P, N, Rm, tm, K, dist, C, ldir, lrad, lighting, rough, image, depth, edge, sharp,
                min_cos, falloff, tol, rel_tol, view, topw, topv, topc, tops, topp):  # pragma: no cover (compiled)
    """Offer view ``view`` to the texels ``texels`` (indices; module docstring). Image arrays are
    the view's crop; ``K`` is the crop's camera matrix. Each texel's best views keep their weight
    (``topw``), index (``topv``), colour (``topc``), diffuse shading (``tops``, 1 without
    ``lighting``) and specular reflection at each roughness (``topp``, 0 without). Returns the
    number of texels the view sees."""
    n = texels.shape[0]
    h, w = depth.shape
    last = topw.shape[1] - 1
    seen = np.zeros(n, np.uint8)
    for k in range(n):
        i = texels[k]
        d0, d1, d2 = C[0] - P[i, 0], C[1] - P[i, 1], C[2] - P[i, 2]
        dn = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        cos = (N[i, 0] * d0 + N[i, 1] * d1 + N[i, 2] * d2) / dn
        if cos < min_cos:
            continue
        u, v, z = _project(P[i], Rm, tm, K, dist)
        if z <= 0 or u < 0 or v < 0 or u >= w - 1 or v >= h - 1:
            continue
        iu = int(u)
        iv = int(v)
        fu = u - iu
        fv = v - iv
        zt = z - tol - rel_tol * z
        if (depth[iv, iu] < zt or depth[iv, iu + 1] < zt or depth[iv + 1, iu] < zt
                or depth[iv + 1, iu + 1] < zt):
            continue  # the model hides the texel from this view
        e00, e01, e10, e11 = edge[iv, iu], edge[iv, iu + 1], edge[iv + 1, iu], edge[iv + 1, iu + 1]
        if min(e00, e01, e10, e11) < 1.0:
            continue  # its footprint leaves the product's mask or the model's outline
        a, b, c, d = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
        e = a * e00 + b * e01 + c * e10 + d * e11
        sh = a * sharp[iv, iu] + b * sharp[iv, iu + 1] + c * sharp[iv + 1, iu] + d * sharp[iv + 1, iu + 1]
        res = K[0, 0] / z
        wt = cos * res * res * min((e - 1.0) / falloff, 1.0) * sh
        if wt <= 0 or wt <= topw[i, last]:
            continue
        S0 = S1 = S2 = 1.0
        if lighting:
            S0, S1, S2 = _shading(N[i], d0 / dn, d1 / dn, d2 / dn, ldir, lrad)
            if (S0 + S1 + S2) / 3.0 < MIN_SHADING:
                continue
        c0, c1, c2 = _bilinear3(image, u, v)
        seen[k] = 1
        j = _keep(i, wt, view, topw, topv, topc, tops, topp)
        topc[i, j, 0], topc[i, j, 1], topc[i, j, 2] = c0, c1, c2
        tops[i, j, 0], tops[i, j, 1], tops[i, j, 2] = S0, S1, S2
        if lighting:
            _specular(topp[i, j], N[i], d0 / dn, d1 / dn, d2 / dn, ldir, lrad, rough)
        else:
            for r in range(topp.shape[2]):
                topp[i, j, r] = 0.0
    return int(seen.sum())
