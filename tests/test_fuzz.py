"""Hostile files: seeded byte flips of every container leanbake writes, under `info` and `check`.

The mutants run through the public API in one child process (``fuzzdriver.py``)
with a hard timeout, so a hang fails the test instead of blocking the suite,
and with RuntimeWarnings raised as errors.  A sample of them also runs through
the command line, to pin the exit codes and the one-line messages.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import fuzzdriver
from conftest import run_cli

SEED = 20261215
MUTANTS = 200
#: Every pixel format of every container in the registry, and the JSON manifest.
CONTAINERS = fuzzdriver.targets()
INFO_CODES = {0, 1}
CHECK_CODES = {0, 1, 3}  # clean, problems found, could not run
CLI_SAMPLE = 1  # mutants per container run through the command line


def test_fuzz_byte_flips_info_and_check(tmp_path):
    driver = Path(fuzzdriver.__file__)
    p = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", str(driver), str(tmp_path),
                        str(SEED), str(MUTANTS), *CONTAINERS],
                       capture_output=True, text=True, timeout=240, cwd=driver.parent)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout)
    failures = res["failures"]
    assert not failures, "\n\n".join(f"{f['container']} mutant {f['mutant']} under {f['verb']}:\n"
                                     f"{f['traceback']}" for f in failures[:5])
    assert set(res["containers"]) == set(CONTAINERS)
    for name, st in res["containers"].items():
        assert st["info_ok"] + st["info_error"] == MUTANTS
        assert st["check_clean"] + st["check_problems"] + st["check_error"] == MUTANTS
        assert st["info_error"] > 0, f"no {name} mutant was refused: the mutation does not reach the parser"
        assert st["check_problems"] > 0

    # A sample through the command line: documented exit codes, one line on stderr, a summary.
    for ci, name in enumerate(CONTAINERS):
        st = res["containers"][name]
        target, mpath = Path(st["file"]), Path(st["manifest"])
        original = target.read_bytes()
        for i in range(CLI_SAMPLE):
            target.write_bytes(fuzzdriver.mutate(original, np.random.default_rng([SEED, ci, i])))
            info = run_cli("info", target)
            assert info.returncode in INFO_CODES and "Traceback" not in info.stderr, info.stderr
            assert len(info.stderr.strip().splitlines()) <= 1, info.stderr
            chk = subprocess.run([sys.executable, "-m", "leanbake", "check", str(mpath)],
                                 capture_output=True, text=True, timeout=60)
            assert chk.returncode in CHECK_CODES and "Traceback" not in chk.stderr, chk.stderr
            if chk.returncode in (0, 1):
                assert chk.stdout.strip().splitlines()[-1].startswith("check: ")
            assert "RuntimeWarning" not in chk.stderr
        target.write_bytes(original)


def test_check_one_bad_texture_does_not_stop_the_run(tmp_path):
    """The EXR cases of the adversarial pass: each bad file is one problem line, then the summary."""
    from conftest import height_png
    rng = np.random.default_rng(3)
    for n in ("a", "b"):
        height_png(tmp_path / f"{n}.png", rng.uniform(0, 1, (16, 16)))
        run_cli("bake", tmp_path / f"{n}.png", "--format", "exr", "-o", tmp_path / "out", "-q", check=True)
    broken = {tmp_path / "out" / "a.lean1.exr": b"leanbake:semantics",  # a name that is not UTF-8
              tmp_path / "out" / "b.lean2.exr": b"channels"}  # OpenImageIO's multi-line error
    for path, name in broken.items():
        data = bytearray(path.read_bytes())
        data[data.index(name)] = 0xFF
        path.write_bytes(bytes(data))
    p = run_cli("check", tmp_path / "out")
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    lines = p.stdout.splitlines()
    assert all(x.startswith((str(tmp_path / "out"), "check: ")) for x in lines), lines  # one line each
    for path in broken:
        assert any(x.startswith(f"{path}: ") for x in lines)
    assert lines[-1].startswith("check: FAILED: 2 manifests, 4 textures")
    for path in broken:
        i = run_cli("info", path)
        assert i.returncode in INFO_CODES and "Traceback" not in i.stderr
        assert len(i.stderr.strip().splitlines()) <= 1
