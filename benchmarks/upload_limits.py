"""Memory of the API process while it refuses an upload holding a decompression bomb.

A small real capture (the simulated ``ci`` rig at 160 x 120) is zipped with one more image:
a PNG of SIZE x SIZE pixels of zeros (20000 x 20000 by default: about 1.2 MB compressed, 1.2 GB
decoded). The upload goes to the station's API (the app in a fresh process, the test client,
no workers), and the process's peak resident memory (``ru_maxrss``) is printed before and
after, with the answer and its time. A station refuses it from the image's header (413);
``--size 10000`` is exactly the default per-image limit (100 megapixels), which is accepted
and decoded.

    .venv/bin/python benchmarks/upload_limits.py [--size 20000]
"""
from __future__ import annotations

import argparse
import struct
import subprocess
import sys
import tempfile
import zipfile
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def blank_png(w: int, h: int) -> bytes:
    """An RGB PNG of zeros, compressed row by row (never held decoded)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = b"\0" * (1 + 3 * w)
    idat = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


MEASURE = r"""
import resource, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, sys.argv[2])
import cv2, numpy                      # the decoders are loaded before the baseline is taken
from fastapi.testclient import TestClient
from station.app import create_app
from station.config import load_settings
settings = load_settings(data_dir=Path(tempfile.mkdtemp()), stages="tests.station.fakestages:STAGES")
c = TestClient(create_app(settings), raise_server_exceptions=False)
data = Path(sys.argv[1]).read_bytes()
c.get("/api/v1/health")
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
r = c.post("/api/v1/uploads", files={"file": ("capture.zip", data, "application/zip")}, data={"sku": "BOMB-1"})
dt = time.perf_counter() - t0
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"answer {r.status_code} in {dt:.2f} s; peak RSS {before:.0f} MiB before, {after:.0f} MiB after "
      f"(+{after - before:.0f} MiB)")
print(f"  {r.text[:300]}")
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=20000, help="side of the extra image, px")
    args = ap.parse_args()

    from sim.capture import simulate_capture
    from sim.rig import rig_preset

    with tempfile.TemporaryDirectory() as tmp:
        cap = Path(tmp) / "cap"
        simulate_capture(cap, "040101", rig=rig_preset("ci", 160, 120), seed=1)
        bomb = Path(tmp) / "bomb.zip"
        with zipfile.ZipFile(bomb, "w") as zf:
            for p in sorted(cap.rglob("*")):
                if p.is_file() and "truth" not in p.relative_to(cap).parts:
                    zf.write(p, "capture/" + str(p.relative_to(cap)))
            zf.writestr("capture/images/c99_t00.png", blank_png(args.size, args.size))
        print(f"upload: {bomb.stat().st_size / 2**20:.1f} MiB zip, a {args.size} x {args.size} PNG "
              f"({args.size ** 2 / 1e6:.0f} megapixels) among a real capture's images")
        out = subprocess.run([sys.executable, "-c", MEASURE, str(bomb), str(ROOT)], capture_output=True, text=True,
                             cwd=ROOT)
        print(out.stdout.rstrip() or out.stderr[-2000:])
        return out.returncode


if __name__ == "__main__":
    raise SystemExit(main())
