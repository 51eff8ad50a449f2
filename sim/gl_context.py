"""The one OpenGL context and renderer the simulated rig renders with (pyrender, EGL through
Mesa by default).

Creating a context is slow, so one is kept for the whole process, with framebuffers for the
few region sizes rendered (`_Renderer`); `render_scene` renders a scene in it and
`release_renderers` frees it. ``render_lock`` serialises everything that uses it: scenes may be
rendered from any thread. Scenes are `OrderedScene`s, whose lights are bound in the same order
in every process, so that equal scenes give equal images.

Importing this module selects the EGL platform (unless ``PYOPENGL_PLATFORM`` says otherwise)
before pyrender loads, so the other render modules import it before pyrender.
"""
from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
if not hasattr(np, "infty"):  # pyrender 0.1.45 uses the alias that numpy 2 removed
    np.infty = np.inf

import pyrender  # noqa: E402

from sim.errors import RenderError  # noqa: E402


class _Renderer(pyrender.Renderer):
    """pyrender's renderer with a switch between its 4x multisampled framebuffer and a
    single-sample one (``samples = 0``) that samples depth at pixel centres."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.samples = 4
        self._fb_sets: "OrderedDict[tuple[int, int, int], tuple]" = OrderedDict()

    _FB_ATTRS = ("_main_fb", "_main_cb", "_main_db", "_main_fb_ms", "_main_cb_ms", "_main_db_ms", "_main_fb_dims")
    #: Memory kept in framebuffer sets, one per (samples, width, height) rendered, bytes.
    FB_BUDGET = 96 << 20

    def _configure_main_framebuffer(self):
        from OpenGL.GL import (GL_DEPTH_COMPONENT24, GL_RENDERBUFFER, GL_RGBA, glBindRenderbuffer,
                               glRenderbufferStorageMultisample)

        key = (self.samples, self.viewport_width, self.viewport_height)
        fbs = self._fb_sets.get(key)
        if fbs is not None:
            self._fb_sets.move_to_end(key)
            for name, value in zip(self._FB_ATTRS, fbs):
                setattr(self, name, value)
            return
        def size(k):  # colour + depth, 4 bytes each, multisampled and resolved
            return k[1] * k[2] * 8 * (max(k[0], 1) + 1)

        while self._fb_sets and sum(map(size, self._fb_sets)) + size(key) > self.FB_BUDGET:
            _, old = self._fb_sets.popitem(last=False)
            for name, value in zip(self._FB_ATTRS, old):
                setattr(self, name, value)
            self._delete_main_framebuffer()
        for name in self._FB_ATTRS[:-1]:
            setattr(self, name, None)
        self._main_fb_dims = (None, None)
        super()._configure_main_framebuffer()
        if self.samples != 4:
            w, h = self.viewport_width, self.viewport_height
            glBindRenderbuffer(GL_RENDERBUFFER, self._main_cb_ms)
            glRenderbufferStorageMultisample(GL_RENDERBUFFER, self.samples, GL_RGBA, w, h)
            glBindRenderbuffer(GL_RENDERBUFFER, self._main_db_ms)
            glRenderbufferStorageMultisample(GL_RENDERBUFFER, self.samples, GL_DEPTH_COMPONENT24, w, h)
        self._fb_sets[key] = tuple(getattr(self, n) for n in self._FB_ATTRS)

    def _read_main_framebuffer(self, scene, flags):
        """As pyrender's, but a colour pass reads back colour only (pyrender also reads and
        linearises the depth buffer, which costs as much as the colour)."""
        from OpenGL.GL import (GL_COLOR_BUFFER_BIT, GL_DRAW_FRAMEBUFFER, GL_LINEAR, GL_READ_FRAMEBUFFER, GL_RGBA,
                               GL_UNSIGNED_BYTE, glBindFramebuffer, glBlitFramebuffer, glReadPixels)
        from pyrender.constants import RenderFlags

        if flags & RenderFlags.DEPTH_ONLY or not flags & RenderFlags.RGBA:
            return super()._read_main_framebuffer(scene, flags)
        width, height = self._main_fb_dims
        glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb_ms)
        glBindFramebuffer(GL_DRAW_FRAMEBUFFER, self._main_fb)
        glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL_COLOR_BUFFER_BIT, GL_LINEAR)
        glBindFramebuffer(GL_READ_FRAMEBUFFER, self._main_fb)
        buf = glReadPixels(0, 0, width, height, GL_RGBA, GL_UNSIGNED_BYTE)
        color = np.frombuffer(buf, dtype=np.uint8).reshape((height, width, 4))
        return np.flip(color, axis=0), None

    def delete(self):
        for fbs in self._fb_sets.values():
            for name, value in zip(self._FB_ATTRS, fbs):
                setattr(self, name, value)
            self._delete_main_framebuffer()
        self._fb_sets.clear()
        super().delete()


class OrderedScene(pyrender.Scene):
    """pyrender's scene with its lights in the order they were added.

    pyrender keeps light nodes in sets and gives them the shader's light slots in iteration
    order, which follows the nodes' addresses and so changes from process to process. The
    shader sums the lights in slot order, and the same float terms summed in another order
    round a few pixels of an image one level apart: captures with the same seed differed
    between runs. In insertion order, every process binds the lights alike."""

    def __init__(self, *args, **kwargs):
        self._added: dict[pyrender.Node, int] = {}
        super().__init__(*args, **kwargs)

    def add_node(self, node, parent_node=None):
        self._added.setdefault(node, len(self._added))
        super().add_node(node, parent_node)

    @property
    def light_nodes(self):
        return sorted(super().light_nodes, key=self._added.__getitem__)


@dataclass
class _Context:
    offscreen: pyrender.OffscreenRenderer
    renderer: _Renderer


# One OpenGL context for every resolution: framebuffers are kept per size, and meshes uploaded
# to one context cannot be drawn in another. (pyrender's EGL platform terminates the shared
# EGL display when any of its renderers is deleted, which would end every other context.)
_ctx: _Context | None = None
render_lock = threading.RLock()


def shared_context() -> _Context:
    """The process's one context (created on first use)."""
    global _ctx
    with render_lock:
        if _ctx is None:
            try:
                off = pyrender.OffscreenRenderer(64, 64)
            except Exception as exc:
                raise RenderError(f"cannot create a headless renderer "
                                  f"(PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}): {exc}") from exc
            off._renderer = _Renderer(64, 64)
            _ctx = _Context(off, off._renderer)
            _release_current(_ctx)
        return _ctx


def _release_current(ctx: _Context) -> None:
    """Detach the context from this thread (pyrender's EGL platform leaves it current, and a
    context current in one thread cannot be made current in another)."""
    platform = ctx.offscreen._platform
    if os.environ.get("PYOPENGL_PLATFORM") == "egl" and getattr(platform, "_egl_display", None) is not None:
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        eglMakeCurrent(platform._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)


class ContextLost(Exception):
    """The shared EGL display was terminated by another renderer in this process."""


def render_scene(ctx: _Context, scene: pyrender.Scene, flags: int, samples: int):
    """Render ``scene`` in the shared context ``ctx`` with that many samples per pixel."""
    global _ctx
    from OpenGL.error import GLError

    ctx.renderer.samples = samples
    try:
        return ctx.offscreen.render(scene, flags=flags)
    except GLError as exc:
        if "eglMakeCurrent" in str(exc):
            _ctx = None
            raise ContextLost() from exc
        raise RenderError(f"rendering failed: {exc}") from exc
    finally:
        ctx.renderer.samples = 4
        if _ctx is ctx:
            _release_current(ctx)


def release_renderers() -> None:
    """Free the renderer and its OpenGL context (a later render creates a new one)."""
    global _ctx
    with render_lock:
        if _ctx is not None:
            ctx, _ctx = _ctx, None
            ctx.offscreen.delete()
