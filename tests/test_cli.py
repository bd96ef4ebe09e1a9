"""The command line end to end: outputs, --json, --quiet, exit codes, presets, ``info``,
every bad-input case with its own one-line error, and nothing lost on failure or
interruption."""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from conftest import height_png, normal_png, run_cli, write_image
from leanbake.core import pipeline
from leanbake.formats import dds
from leanbake.formats import exr, exr_raw
from leanbake.options import BakeOptions
from leanbake.errors import OutputError
from leanref import decode_manifest


PROGRESS = re.compile(r"^leanbake +\d+\.\ds ")


@pytest.fixture
def heights(tmp_path, rng):
    return height_png(tmp_path / "rock.png", rng.random((20, 24)))


def files_of(d):
    """{name: bytes} of every file in ``d``."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())} if d.exists() else {}


def temp_files(d):
    return [p.name for p in d.iterdir() if p.name.startswith(".") and ".tmp" in p.name]


def assert_one_line_error(p, *fragments):
    """Exit 1, a single 'leanbake: error:' line on stderr naming every fragment, no traceback.

    Progress lines ("leanbake   0.0s ...") may precede it; nothing else may appear.
    """
    assert p.returncode == 1, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and not PROGRESS.match(ln)]
    assert "Traceback" not in p.stderr
    assert len(lines) == 1, lines
    assert lines[0].startswith("leanbake: error: ")
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# --------------------------------------------------------------------------
# Successful runs
# --------------------------------------------------------------------------

def test_bake_writes_the_pair_and_reports_the_kind(heights, tmp_path):
    """A plain run writes NAME.lean1/2 .exr/.dds + manifest, and says which kind was used."""
    out = tmp_path / "out"
    p = run_cli("bake", heights, "-o", out, "--height-scale", "3")
    assert p.returncode == 0, p.stderr
    assert sorted(files_of(out)) == [".leanbake.lock", "rock.lean.json", "rock.lean1.dds", "rock.lean1.exr",
                                     "rock.lean2.dds", "rock.lean2.exr"]
    assert "(height)" in p.stderr and p.stdout == ""
    assert not temp_files(out)


def test_json_summary(heights, tmp_path, rng):
    """--json prints one JSON document on stdout listing each input's kind, files and precision."""
    nmap = normal_png(tmp_path / "pebbles.png", np.broadcast_to([0.0, 0.0, 1.0], (8, 8, 3)))
    out = tmp_path / "out"
    p = run_cli("bake", heights, nmap, "-o", out, "--json", "--quiet")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["ok"] is True
    assert [(r["name"], r["kind"]) for r in doc["results"]] == [("rock", "height"), ("pebbles", "normal")]
    for r in doc["results"]:
        assert all(os.path.exists(t) for t in r["textures"]) and len(r["textures"]) == 4
        assert os.path.exists(r["manifest"])
        assert set(r["precision"]) == {"exr", "dds"}


def test_json_progress_is_one_json_object_per_stderr_line(heights, tmp_path, rng):
    """--json without --quiet: every stderr line is a JSON object, steps with elapsed seconds and
    [item, total], the closing summary as a message; stdout stays the one result document."""
    nmap = normal_png(tmp_path / "pebbles.png", np.broadcast_to([0.0, 0.0, 1.0], (8, 8, 3)))
    p = run_cli("bake", heights, nmap, "-o", tmp_path / "out", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["ok"] is True
    lines = [json.loads(line) for line in p.stderr.splitlines()]
    steps = [r for r in lines if "step" in r]
    assert steps and all(r["total"] == 2 and 1 <= r["item"] <= 2 for r in steps)
    assert [r["elapsed_s"] for r in lines] == sorted(r["elapsed_s"] for r in lines)
    assert any("reading" in r["step"] and r["item"] == 2 for r in steps)
    assert all(set(r) in ({"elapsed_s", "item", "total", "step"}, {"elapsed_s", "message"}) for r in lines)


def test_quiet_is_silent(heights, tmp_path):
    """--quiet: nothing at all on stderr or stdout."""
    p = run_cli("bake", heights, "-o", tmp_path / "out", "--quiet")
    assert (p.returncode, p.stdout, p.stderr) == (0, "", "")



@pytest.mark.parametrize("scale,slope_filter", [("1e200", "central"), ("1.7e308", "sobel")])
def test_slopes_past_float_range_are_clamped_quietly(heights, tmp_path, scale, slope_filter):
    """--height-scale so large that slopes square (or sum, for sobel) past float range: every
    texel but flat ones is clamped to n.z = 0.01, and no NumPy warning reaches stderr, with
    --quiet or --json; the textures hold no NaN (check is clean)."""
    for mode in ("--quiet", "--json"):
        out = tmp_path / f"out{mode}"
        p = run_cli("bake", heights, "-o", out, mode, "--height-scale", scale,
                    "--slope-filter", slope_filter, "--max-clamped", "1")
        assert p.returncode == 0, p.stderr
        assert "Warning" not in p.stderr
        if mode == "--json":
            assert all(json.loads(ln) for ln in p.stderr.splitlines())
        else:
            assert p.stderr == ""
        doc = json.loads((out / "rock.lean.json").read_text())
        assert doc["stats"]["clamped_texels"] == 20 * 24
        assert run_cli("check", out).returncode == 0


@pytest.mark.parametrize("args", [
    ["bake", "x.png"],                                  # missing -o
    ["bake", "x.png", "-o", "o", "--kind", "bump"],     # bad choice
    ["bake", "x.png", "-o", "o", "--frobnicate"],       # unknown option
    ["bake", "-o", "o"],                                # no input
    ["bake", "a.png", "b.png", "-o", "o", "--name", "n"],  # --name with several inputs
])
def test_usage_errors_exit_2(args, tmp_path):
    assert run_cli(*args).returncode == 2


def test_info_on_every_output(heights, tmp_path):
    """``leanbake info`` reads the EXR, the DDS and the manifest (text and --json)."""
    out = tmp_path / "out"
    run_cli("bake", heights, "-o", out, "-q", check=True)
    for f, container in [("rock.lean1.exr", "exr"), ("rock.lean2.dds", "dds"), ("rock.lean.json", "manifest")]:
        p = run_cli("info", out / f, "--json")
        assert p.returncode == 0, p.stderr
        doc = json.loads(p.stdout)
        assert doc["container"] == container
        if container != "manifest":
            assert doc["mip_count"] == 5 and doc["level_sizes"][0] == [24, 20]
        assert run_cli("info", out / f).returncode == 0
    assert_one_line_error(run_cli("info", heights), "rock.png", "not a DDS, EXR, KTX2 or leanbake manifest")


# --------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------

def test_presets_select_containers_and_convention(heights, tmp_path):
    """unreal: DDS only, -Y; godot: DDS only, +Y; explicit flags override the preset."""
    run_cli("bake", heights, "-o", tmp_path / "ue", "--preset", "unreal", "-q", check=True)
    run_cli("bake", heights, "-o", tmp_path / "gd", "--preset", "godot", "-q", check=True)
    run_cli("bake", heights, "-o", tmp_path / "ov", "--preset", "unreal", "--format", "exr,dds",
            "--normal-y", "gl", "-q", check=True)
    docs = {d: json.loads((tmp_path / d / "rock.lean.json").read_text()) for d in ("ue", "gd", "ov")}
    assert {t["container"] for t in docs["ue"]["textures"]} == {"dds"}
    assert {t["container"] for t in docs["gd"]["textures"]} == {"dds"}
    # no --shininess: "auto" writes float16 (DXGI 10), which both engines keep as it is
    assert {t["pixel_format"]["dxgi_format"] for d in ("ue", "gd") for t in docs[d]["textures"]} == {10}
    assert [docs[d]["engine_precision"]["engine"] for d in ("ue", "gd")] == ["unreal", "godot"]
    assert {t["container"] for t in docs["ov"]["textures"]} == {"exr", "dds"}
    assert [docs[d]["conventions"]["normal_y"] for d in ("ue", "gd", "ov")] == ["dx", "gl", "gl"]
    # -Y really flips B.y: unreal's B.y is the negative of the gl bake's
    by_ue = decode_manifest(tmp_path / "ue" / "rock.lean.json")["dds"]["levels"][0][..., 4]
    by_gl = decode_manifest(tmp_path / "ov" / "rock.lean.json")["dds"]["levels"][0][..., 4]
    assert np.abs(by_ue + by_gl).max() <= 1e-4 < np.abs(by_gl).max()


def test_preset_from_path_and_bad_presets(heights, tmp_path):
    """A .toml path works; an unknown preset name or key is a one-line error."""
    good = tmp_path / "mine.toml"
    good.write_text('[bake]\nformats = ["exr"]\nexr_type = "float"\nedge = "clamp"\n')
    run_cli("bake", heights, "-o", tmp_path / "o", "--preset", good, "-q", check=True)
    doc = json.loads((tmp_path / "o" / "rock.lean.json").read_text())
    assert [t["pixel_format"] for t in doc["textures"]] == [{"exr_type": "float"}] * 2
    assert doc["conventions"]["edge"] == "clamp"
    assert_one_line_error(run_cli("bake", heights, "-o", tmp_path / "o", "--preset", "quake"),
                          "unknown preset 'quake'")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bake]\nsharpen = 3\n")
    assert_one_line_error(run_cli("bake", heights, "-o", tmp_path / "o", "--preset", bad),
                          "bad.toml", "unknown key(s) in [bake]: sharpen")


# --------------------------------------------------------------------------
# Bad input: one test each, one clear line naming the file and the problem
# --------------------------------------------------------------------------

def bake_fails(tmp_path, path, *fragments, extra=()):
    out = tmp_path / "out"
    p = run_cli("bake", path, "-o", out, *extra)
    assert_one_line_error(p, str(path), *fragments)
    assert not out.exists() or not any(out.iterdir())


def test_missing_file(tmp_path):
    bake_fails(tmp_path, tmp_path / "nope.png", "no such file")


def test_corrupt_file(tmp_path, rng):
    bad = tmp_path / "junk.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
    bake_fails(tmp_path, bad, "cannot read image")


def test_unknown_format(tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_text("just some text, not an image\n")
    bake_fails(tmp_path, bad, "cannot read image")


def test_truncated_png(tmp_path, rng):
    """A real PNG cut in half: the pixel data ends early."""
    full = height_png(tmp_path / "full.png", rng.random((64, 64))).read_bytes()
    cut = tmp_path / "cut.png"
    cut.write_bytes(full[: len(full) // 2])
    bake_fails(tmp_path, cut, "cannot read pixels")


@pytest.mark.parametrize("cut", [0.1, 0.5, 0.97])
@pytest.mark.parametrize("damage", ["truncated", "crc"])
def test_map_damaged_midway_fails_in_one_line_while_decoded_beside_the_statistics(tmp_path, rng, cut, damage):
    """A one-channel map of many bands is decoded as the statistics pass reads it, on its threads:
    a file cut short, or with a corrupt byte in its pixel data (libpng's CRC error), still ends in
    one line naming the file and the reason (libpng's own message caught), exit 1, nothing written."""
    full = height_png(tmp_path / "full.png", rng.random((1200, 700))).read_bytes()
    bad = tmp_path / "bad.png"
    at = int(len(full) * cut)
    if damage == "truncated":
        bad.write_bytes(full[:at])
    else:
        bad.write_bytes(full[:at] + bytes([full[at] ^ 0x55]) + full[at + 1:])
    p = run_cli("bake", bad, "-o", tmp_path / "out", "--format", "exr,dds")
    assert_one_line_error(p, str(bad), "cannot read pixels")
    assert "libpng" not in p.stderr
    assert not (tmp_path / "out").exists() or not any(n for n in (tmp_path / "out").iterdir()
                                                      if not n.name.startswith("."))


def _png(width, height):
    """A PNG whose IHDR declares ``width`` x ``height`` (CRCs valid), 16-bit grey."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


def test_zero_size_image(tmp_path):
    """OpenImageIO cannot write a 0x4 image, so this is a PNG whose header says width 0."""
    zero = tmp_path / "zero.png"
    zero.write_bytes(_png(0, 4))
    bake_fails(tmp_path, zero, "IHDR")


@pytest.mark.parametrize("ext", ["tif", "exr"])
def test_five_channels(tmp_path, rng, ext):
    path = write_image(tmp_path / f"five.{ext}", rng.random((4, 4, 5)).astype(np.float32))
    bake_fails(tmp_path, path, "5 channels")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_pixels(tmp_path, value):
    h = np.zeros((6, 6), np.float32)
    h[2, 3] = value
    path = write_image(tmp_path / "bad.exr", h)
    bake_fails(tmp_path, path, "1 pixel values are NaN or Inf")


def test_normal_map_facing_away(tmp_path, rng):
    """z <= 0 on most texels: not a tangent-space normal map (even with --max-clamped 1)."""
    n = np.dstack([rng.uniform(-0.3, 0.3, (8, 8, 2)), -np.ones((8, 8, 1))])
    n[:2, :, 2] = 1  # a quarter of the map is fine
    path = write_image(tmp_path / "away.exr", n.astype(np.float32))
    bake_fails(tmp_path, path, "n.z <= 0 at 48 of 64 texels", extra=("--max-clamped", "1"))


def test_too_large(tmp_path):
    path = write_image(tmp_path / "wide.png", np.zeros((1, 16385), np.uint8))
    bake_fails(tmp_path, path, "16385x1", "16384")


def test_output_dir_under_a_regular_file(heights, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a directory")
    p = run_cli("bake", heights, "-o", blocker / "out")
    assert_one_line_error(p, str(blocker / "out"), "cannot create output directory")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into read-only directories")
def test_output_dir_read_only(heights, tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        assert_one_line_error(run_cli("bake", heights, "-o", out), str(out), "not writable")
    finally:
        out.chmod(0o755)


# --------------------------------------------------------------------------
# Nothing lost
# --------------------------------------------------------------------------

def test_failed_bake_keeps_earlier_outputs(heights, tmp_path):
    """A later bake of bad data under the same name changes nothing and leaves no temp files."""
    out = tmp_path / "out"
    run_cli("bake", heights, "-o", out, "-q", check=True)
    before = files_of(out)
    nan = np.zeros((4, 4), np.float32)
    nan[0, 0] = np.nan
    bad = write_image(tmp_path / "rock.exr", nan)
    assert run_cli("bake", bad, "-o", out).returncode == 1
    assert files_of(out) == before
    assert not temp_files(out)


@pytest.mark.parametrize("target", ["exr", "dds"])
def test_writer_failure_midway_keeps_earlier_outputs(heights, tmp_path, monkeypatch, target):
    """A writer that dies after some files were staged: the earlier outputs are byte-identical
    and every staged temporary file is gone."""
    out = tmp_path / "out"
    pipeline.bake(heights, out, BakeOptions(height_scale=2.0))
    before = files_of(out)
    calls = []
    # the raw EXR writer's rows and planes both go through _write
    writer, method = {"exr": (exr_raw.RawExrStream, "_write"), "dds": (dds.DdsStreamWriter, "write_rows")}[target]
    real = getattr(writer, method)

    def dying(self, *a, **kw):
        if self.path not in calls:
            calls.append(self.path)
        if self.path == calls[-1] and len(calls) == 2:  # the second texture of this container
            with open(self.path, "wb") as f:
                f.write(b"partial")
            raise OutputError(f"{self.path}: disk full (simulated)")
        return real(self, *a, **kw)

    monkeypatch.setattr(writer, method, dying)
    with pytest.raises(OutputError, match="simulated"):
        pipeline.bake(heights, out, BakeOptions(height_scale=5.0))
    assert len(calls) == 2
    assert files_of(out) == before
    assert not temp_files(out)


#: Runs the real CLI, but holds the bake for 30 s just before it stages the manifest (all
#: textures staged, nothing committed), so SIGTERM lands mid-bake however loaded the machine.
HELD_BAKE = """
import sys, time
from leanbake import fileio
stage_manifest = fileio.OutputSet.write_text
def held(self, *args):
    time.sleep(30)
    return stage_manifest(self, *args)
fileio.OutputSet.write_text = held
from leanbake.cli import main
main(sys.argv[1:], prog_name="leanbake")
"""


def test_sigterm_during_bake_keeps_earlier_outputs(tmp_path, rng):
    """SIGTERM to a running bake subprocess once its textures are staged: exit 130, the
    earlier outputs of the same name are byte-identical and no temporary file remains."""
    out = tmp_path / "out"
    small = height_png(tmp_path / "small.png", rng.random((16, 16)))
    run_cli("bake", small, "-o", out, "--name", "tex", "-q", check=True)
    before = files_of(out)
    other = height_png(tmp_path / "other.png", rng.random((64, 48)))
    proc = subprocess.Popen([sys.executable, "-c", HELD_BAKE, "bake", str(other), "-o", str(out),
                             "--name", "tex", "-q"], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(temp_files(out)) < 4 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the bake ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert files_of(out) == before
    assert not temp_files(out)


@pytest.mark.parametrize("args, words", [
    (["report", "--mip-filter", "bogus", "x.png"], ["--mip-filter", "bogus", "leanbake report --help"]),
    (["bake", "--no-such-flag", "x.png"], ["--no-such-flag"]),
    (["bake"], ["INPUTS"]),
    (["nosuch"], ["nosuch"]),
    (["bake", "x.png", "-o", "out", "--edge", "sideways"], ["--edge", "sideways"]),
])
def test_usage_errors_are_one_line_with_exit_2(tmp_path, args, words):
    """click's three-line usage errors (Usage / Try / Error) come out as one line, exit 2."""
    p = subprocess.run([sys.executable, "-m", "leanbake", *args], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("leanbake: error: "), p.stderr
    assert all(w in lines[0] for w in words), lines[0]
    assert p.stdout == "" and not list(tmp_path.iterdir())


#: Runs the real CLI, and sends SIGTERM into the window between ``mkstemp`` creating the third
#: staged file and the file being recorded for cleanup.  The signal goes (``pthread_kill``) to a
#: helper thread that does not block it, as the kernel may pick an OpenImageIO worker thread for a
#: process-directed SIGTERM; the script waits (wakeup fd) until the C handler has run, then calls
#: a Python function, where Python runs the command's handler in the main thread.
SIGTERM_IN_STAGE = """
import os, select, signal, sys, tempfile, threading
helper_ready, stop = threading.Event(), threading.Event()
helper = threading.Thread(target=lambda: (helper_ready.set(), stop.wait()), daemon=True)
helper.start()
helper_ready.wait()
r, w = os.pipe()
os.set_blocking(w, False)
signal.set_wakeup_fd(w)
real_mkstemp, calls = tempfile.mkstemp, []
def mkstemp(*args, **kwargs):
    made = real_mkstemp(*args, **kwargs)
    calls.append(made[1])
    if len(calls) == 3:
        signal.pthread_kill(helper.ident, signal.SIGTERM)
        if not select.select([r], [], [], 30)[0]:
            sys.exit("the SIGTERM never reached its handler")
        (lambda: None)()  # a Python call: where a pending handler runs
        print("SIGNAL-HANDLED-IN-WINDOW", file=sys.stderr, flush=True)
    return made
tempfile.mkstemp = mkstemp
from leanbake.cli import main
main(sys.argv[1:], prog_name="leanbake")
"""


def test_sigterm_between_creating_and_recording_a_temp_file(tmp_path, rng):
    """SIGTERM handled in the main thread right after mkstemp created a staged file, before
    the file is recorded for cleanup: exit 130, earlier outputs unchanged, no temporary file."""
    out = tmp_path / "out"
    small = height_png(tmp_path / "small.png", rng.random((16, 16)))
    run_cli("bake", small, "-o", out, "--name", "tex", "-q", check=True)
    before = files_of(out)
    other = height_png(tmp_path / "other.png", rng.random((64, 48)))
    p = subprocess.run([sys.executable, "-c", SIGTERM_IN_STAGE, "bake", str(other), "-o", str(out),
                        "--name", "tex", "-q"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 130, p.stderr
    assert not temp_files(out)
    assert files_of(out) == before
    assert "interrupted" in p.stderr and "Traceback" not in p.stderr
    assert "SIGNAL-HANDLED-IN-WINDOW" in p.stderr  # held back until the file was recorded


def test_lazy_command_modules_define_exactly_the_commands_named_for_them():
    """LAZY_COMMANDS names each click command of the modules imported on demand, and only those
    (a command added to a module but not to the table would be unreachable); the group finds each
    under its name; a bake in a fresh interpreter imports none of them."""
    import importlib
    import subprocess
    import sys

    import click

    from leanbake import cli
    for mod in set(cli.LAZY_COMMANDS.values()):
        module = importlib.import_module(f"leanbake.cli.{mod}")
        defined = {c.name for c in vars(module).values() if isinstance(c, click.Command)}
        assert defined == {k for k, v in cli.LAZY_COMMANDS.items() if v == mod}, mod
    for name in cli.LAZY_COMMANDS:
        assert cli.main.get_command(None, name).name == name
    code = ("import sys; from leanbake.cli import main; main.get_command(None, 'bake'); "
            "print(sorted(m for m in sys.modules if m.startswith('leanbake.cli.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['leanbake.cli.util']"
