"""Peak memory of `leanbake check` and `leanbake info` on a large output.

    python tools/check_memory.py WORKDIR [SIDE]      (SIDE: 8192 by default)

Bakes ``sample_assets/rock_height.png`` (512^2) into EXR half and DDS unorm16,
then writes the SIDE^2 output of the same map tiled (SIDE/512)^2 times: with
the box filter and wrap edges, level k of the tiled bake is level k of the
512^2 bake tiled, and the levels below 512/2^k texels are its mean.  The
manifest is updated (sizes, levels, sha256), so `check` finds it clean.
Then it runs `check` and `info` under ``/usr/bin/time -v`` and prints their
peak resident set sizes.  Needs about 3 GB of disk and 3 GB of memory to
write the files; the checks themselves are what is measured.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from leanbake.core import pipeline
from leanbake.fileio import sha256_file
from leanbake.formats import dds, exr, manifest
from leanbake.options import BakeOptions

ROOT = Path(__file__).resolve().parent.parent


def tiled_output(work: Path, side: int) -> Path:
    src = ROOT / "sample_assets" / "rock_height.png"
    out = work / "out"
    pipeline.bake(src, out, BakeOptions(height_scale=8.0), name="rock")
    mpath = out / "rock.lean.json"
    doc = json.loads(mpath.read_text())
    reps = side // 512
    n = side.bit_length()
    for t in doc["textures"]:
        path = out / t["path"]
        small = exr.read_exr(path).levels if t["container"] == "exr" else dds.read_dds(path).levels
        levels = []
        for k in range(n):
            s = max(1, side >> k)
            if k < len(small) and small[k].shape[0] * reps == s:
                levels.append(np.tile(small[k], (reps, reps, 1)))
            else:  # below the small chain's 1x1: the mean
                levels.append(np.broadcast_to(small[-1], (s, s, 4)))
        if t["container"] == "exr":
            exr.write_exr(str(path), levels, ("R", "G", "B", "A"), t["pixel_format"]["exr_type"],
                          attributes={"leanbake:semantics": ",".join(c["semantic"] for c in t["channels"])})
        else:
            dds.write_dds(path, levels, t["pixel_format"]["dxgi_format"])
        del levels
        t.update(width=side, height=side, levels=n, sha256=sha256_file(path))
    mpath.write_text(manifest.dumps(doc))
    return mpath


def peak_mib(*args) -> tuple[float, int, str]:
    p = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-m", "leanbake", *map(str, args)],
                       capture_output=True, text=True)
    kib = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1))
    secs = re.search(r"Elapsed \(wall clock\) time.*: (\S+)", p.stderr).group(1)
    return kib / 1024, p.returncode, secs


def main() -> None:
    work = Path(sys.argv[1])
    side = int(sys.argv[2]) if len(sys.argv) > 2 else 8192
    mpath = tiled_output(work, side)
    doc = json.loads(mpath.read_text())
    print(f"{side}x{side}, {doc['textures'][0]['levels']} levels:")
    for t in doc["textures"]:
        size = (mpath.parent / t["path"]).stat().st_size
        print(f"  {t['path']}: {size / 2**20:.0f} MiB")
    rss, code, secs = peak_mib("check", mpath)
    print(f"check (EXR half + DDS unorm16 pairs): peak RSS {rss:.0f} MiB, exit {code}, {secs}")
    for fmt in ("exr", "dds"):
        sub = dict(doc, textures=[t for t in doc["textures"] if t["container"] == fmt],
                   precision={fmt: doc["precision"][fmt]})
        one = mpath.with_name(f"rock_{fmt}.lean.json")
        one.write_text(manifest.dumps(sub))
        rss, code, secs = peak_mib("check", one)
        print(f"check ({fmt} pair only): peak RSS {rss:.0f} MiB, exit {code}, {secs}")
    for t in doc["textures"]:
        rss, code, secs = peak_mib("info", mpath.parent / t["path"])
        print(f"info {t['path']}: peak RSS {rss:.0f} MiB, exit {code}, {secs}")


if __name__ == "__main__":
    main()
