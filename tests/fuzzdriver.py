"""Byte-flip fuzzing of every file leanbake writes, through the public API, in one process.

Run by ``test_fuzz.py`` as a child process with a hard timeout (so a hang fails
the test instead of blocking it) and with ``-W error::RuntimeWarning`` (so a
numeric warning that would leak to stderr counts as a failure)::

    python tests/fuzzdriver.py WORKDIR SEED MUTANTS TARGET...

For each TARGET (a registry pixel format key such as ``dds-unorm16``, or
``manifest`` for the JSON manifest; :func:`targets` lists them all) it bakes a
small height map, then for each of MUTANTS seeded byte-flip mutants of that
file calls ``describe_file`` (``leanbake info``) and ``check`` (``leanbake
check``).  The only acceptable outcomes are a result or a ``LeanbakeError``
(one line); anything else is recorded with its traceback.  Prints one JSON
document on stdout; progress (the mutant being tried) goes to stderr, so a
timeout shows which one hung.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

import numpy as np

HEADER_BYTES = 1024  # half of the flips land here, where the parsers look


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """1 to 8 bytes XORed with a random non-zero byte, half of them in the header region."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        span = len(buf) if rng.random() < 0.5 else min(len(buf), HEADER_BYTES)
        buf[int(rng.integers(0, span))] ^= int(rng.integers(1, 256))
    return bytes(buf)


def targets() -> list[str]:
    """Every file kind leanbake writes: each registry pixel format (``dds-unorm16``), and ``manifest``."""
    from leanbake.formats import registry
    return [pf.key for pf in registry.PIXEL_FORMATS] + ["manifest"]


def bake_sample(workdir: Path, target: str) -> tuple[Path, Path]:
    """A 32x32 bake holding ``target``; returns (its manifest, the file to mutate)."""
    from conftest import height_png
    from leanbake.core import pipeline
    from leanbake.formats import registry
    from leanbake.options import BakeOptions

    d = workdir / target
    d.mkdir(parents=True, exist_ok=True)
    src = height_png(d / "h.png", np.random.default_rng(5).uniform(0, 1, (32, 32)))
    pf = registry.by_key("exr-half" if target == "manifest" else target)
    options = BakeOptions(formats=(pf.container,), **{registry.CONTAINERS[pf.container].option: pf.name})
    doc = pipeline.bake(src, d / "out", options, name="h")
    mpath = d / "out" / "h.lean.json"
    if target == "manifest":
        return mpath, mpath
    return mpath, mpath.parent / next(t["path"] for t in doc["textures"] if t["role"] == "lean2")


def fuzz(workdir: Path, seed: int, mutants: int, containers: list[str]) -> dict:
    from leanbake.errors import LeanbakeError
    from leanbake.formats import info
    from leanbake.scene import check

    result = {"containers": {}, "failures": []}
    for ci, container in enumerate(containers):
        mpath, target = bake_sample(workdir, container)
        original = target.read_bytes()
        stats = {"info_ok": 0, "info_error": 0, "check_clean": 0, "check_problems": 0, "check_error": 0,
                 "slowest_s": 0.0}
        for i in range(mutants):
            rng = np.random.default_rng([seed, ci, i])
            data = mutate(original, rng)
            print(f"fuzz: {container} mutant {i}", file=sys.stderr, flush=True)
            target.write_bytes(data)
            t0 = time.monotonic()
            for verb in ("info", "check"):
                try:
                    if verb == "info":
                        info.format_text(info.describe_file(target))
                        stats["info_ok"] += 1
                    else:
                        rep = check.check(mpath)
                        for p in rep.problems:
                            assert "\n" not in p.line(), p.line()
                        stats["check_clean" if rep.ok else "check_problems"] += 1
                except LeanbakeError as e:
                    assert "\n" not in " ".join(str(e).split())
                    stats[f"{verb}_error"] += 1
                except BaseException as e:  # noqa: BLE001 - every other outcome is a failure
                    if isinstance(e, KeyboardInterrupt):
                        raise
                    result["failures"].append({"container": container, "mutant": i, "verb": verb,
                                               "error": f"{type(e).__name__}: {e}",
                                               "traceback": traceback.format_exc()})
                    failed = target.parent / f"failed_{container}_{i}{target.suffix}"
                    failed.write_bytes(data)
            stats["slowest_s"] = max(stats["slowest_s"], round(time.monotonic() - t0, 3))
        target.write_bytes(original)
        result["containers"][container] = {**stats, "manifest": str(mpath), "file": str(target)}
    return result


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    work, seed, n, *names = sys.argv[1:]
    print(json.dumps(fuzz(Path(work), int(seed), int(n), names)))
