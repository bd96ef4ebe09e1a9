"""`leanbake report --gpu-timing`: the real shaders timed with GL timer queries on an EGL device.

Here the device is Mesa's llvmpipe, a CPU rasterizer: ``auto`` must not time
it and must say why in the report; ``on`` times it.  The tests show that the
queries measure the draw, not that any shader is fast: every timed draw is
positive and within the wall-clock time around it, and 16x the shaded pixels
take clearly more device time (no threshold on the time itself).  Without an
EGL device they skip with the reason, or fail under ``LEANBAKE_REQUIRE_GPU=1``
(CI).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time

import numpy as np
import OpenImageIO as oiio
import pytest

import gpu
from conftest import height_png, run_cli
from leanbake.core import maths
from leanbake.evaluation import gputime, preview_gpu, techniques

FAST = ["--max-texels", "16", "--footprint-budget", "1024", "--points", "12", "--shade-pixels", "4096",
        "--max-rounds", "0", "--repeats", "1", "-s", "1000"]


def _surface(n=256):
    y, x = np.mgrid[0:n, 0:n]
    return techniques.Surface("waves", maths.slopes_from_height(
        4 * (0.5 + 0.3 * np.sin(2 * np.pi * x / 16) + 0.1 * np.cos(2 * np.pi * (x + 2 * y) / 37))))


def _device():
    try:
        rec, ctx = gputime.open_device("on")
    except preview_gpu.GpuUnavailable as e:
        gpu.unavailable(str(e))
    return rec, ctx


def _map(tmp_path):
    y, x = np.mgrid[0:32, 0:32]
    return height_png(tmp_path / "a.png", 0.5 + 0.5 * np.sin(2 * np.pi * (2 * x + y) / 32))


def test_cpu_rasterizers_are_told_from_gpus():
    assert gputime.cpu_rasterizer("llvmpipe (LLVM 15.0.6, 256 bits)") == "llvmpipe"
    assert gputime.cpu_rasterizer("softpipe") == "softpipe"
    assert gputime.cpu_rasterizer("Mesa lavapipe") == "lavapipe"
    for name in ("NVIDIA GeForce RTX 3080/PCIe/SSE2", "AMD Radeon RX 6800 (navi21, LLVM 15.0.6, DRM 3.49)",
                 "Mesa Intel(R) UHD Graphics 620 (KBL GT2)", "Apple M1"):
        assert gputime.cpu_rasterizer(name) is None, name


@pytest.mark.gpu
def test_timer_queries_measure_the_draw():
    rec, ctx = _device()
    try:
        assert rec["timed"] and rec["renderer"]
        surface = _surface()
        small = gputime.TimedDraw(ctx, techniques.BY_NAME["lean"], surface, "half", 256, 256)
        big = gputime.TimedDraw(ctx, techniques.BY_NAME["lean"], surface, "half", 1024, 1024)
        for td in (small, big):
            td.times(rec["method"], repeats=0)   # warm-up only
        t_small, t_big = [], []
        for _ in range(9):   # interleaved, so that a change of machine load hits both sizes alike
            for td, out in ((small, t_small), (big, t_big)):
                w0 = time.perf_counter_ns()
                ns = td.time_draw(rec["method"])
                wall = time.perf_counter_ns() - w0
                assert 0 < ns <= wall, (ns, wall)   # the device's clock, inside the wall-clock bracket
                out.append(ns)
        # 16x the shaded pixels: clearly more device time (the draw is measured, not a fixed overhead)
        assert np.median(t_big) > 4 * np.median(t_small), (t_small, t_big)
        # and the draw shaded the viewport: finite lobe values, highlights where the half-vector meets B
        img = big.image()[..., 0]
        assert np.all(np.isfinite(img)) and np.mean(img > 0) > 0.5
        for td in (small, big):
            td.release()
    finally:
        ctx.release()


@pytest.mark.gpu
def test_time_elapsed_queries_run_on_the_device():
    # the GPU method (GL_TIME_ELAPSED around the draw) runs here too; llvmpipe's value covers only
    # the last tiles of a draw (see leanbake.evaluation.gputime), so only its bracket is checked
    rec, ctx = _device()
    try:
        for name in ("plain", "clean", "lean"):
            for enc in ("half", "float", "unorm16"):
                td = gputime.TimedDraw(ctx, techniques.BY_NAME[name], _surface(64), enc, 128, 128)
                td.draw()
                w0 = time.perf_counter_ns()
                ns = td.time_draw("time_elapsed")
                assert 0 < ns <= time.perf_counter_ns() - w0, (name, enc, ns)
                assert np.all(np.isfinite(td.image()))
                td.release()
    finally:
        ctx.release()


@pytest.mark.gpu
def test_every_technique_and_encoding_is_timed_with_on(tmp_path):
    a = _map(tmp_path)
    y, x = np.mgrid[0:32, 0:32]
    b = height_png(tmp_path / "b.png", 0.5 + 0.5 * np.cos(2 * np.pi * (x - 3 * y) / 32))
    out = tmp_path / "rep"
    p = run_cli("report", a, b, "--layer", a, b, *FAST, "--gpu-timing", "on", "--gpu-size", "96x64",
                "-o", out, "-q")
    if p.returncode != 0 and "no EGL" in p.stderr:
        gpu.unavailable(p.stderr.strip())
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "report.json").read_text())
    rec = doc["gpu_timing"]
    assert rec["timed"] and rec["mode"] == "on" and rec["renderer"] and rec["viewport"] == [96, 64]
    assert rec["repeats"] == 7 and rec["method"] in ("time_elapsed", "timestamps")
    if gputime.cpu_rasterizer(rec["renderer"]):
        assert rec["method"] == "timestamps" and "CPU rasterizer" in rec["note"]
    seen = set()
    for srf in doc["surfaces"]:
        for r in srf["results"]:
            g = r["gpu_time"]
            assert len(g["draws_ns"]) == 7 and min(g["draws_ns"]) > 0 and g["pixels"] == 96 * 64
            assert g["q1"] <= g["median"] <= g["q3"] and r["gpu_ms_per_mp"] == g["median"]
            seen.add((r["technique"], r["encoding"]))
    assert len(seen) == 8 * 4   # every technique (single and layered) x every encoding
    rows = list(csv.DictReader((out / "report.csv").open()))
    assert all(float(row["gpu_ms_per_mp"]) > 0 and row["gpu_renderer"] == rec["renderer"] for row in rows)
    md = (out / "report.md").read_text()
    assert "GPU ms/MP (median, IQR)" in md and f"GPU time: the real shaders on {rec['renderer']}" in md
    assert p.stdout == md
    img = oiio.ImageInput.open(str(out / "error_vs_cost.png"))
    assert img.spec().width == 2000   # four cost columns of 5 inches at 100 dpi: time, bytes, ALU, GPU time
    img.close()


@pytest.mark.gpu
def test_auto_records_why_it_did_not_time(tmp_path):
    p = run_cli("report", _map(tmp_path), *FAST, "--json", "-q", "-o", tmp_path / "rep")
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout)["gpu_timing"]
    assert rec["mode"] == "auto"
    if rec["renderer"] is None:
        gpu.unavailable(f"no EGL device: {rec['reason']}")
    cpu = gputime.cpu_rasterizer(rec["renderer"])
    if cpu:   # here: llvmpipe
        assert not rec["timed"] and rec["reason"].startswith(f"{cpu} is a CPU rasterizer")
        assert all(r["gpu_time"] is None for s in json.loads(p.stdout)["surfaces"] for r in s["results"])
        md = (tmp_path / "rep" / "report.md").read_text()
        assert f"GPU time: not measured (--gpu-timing auto): {cpu} is a CPU rasterizer" in md
        assert "GPU ms/MP" not in md
    else:     # a machine with a GPU: auto times it
        assert rec["timed"] and rec["method"] == "time_elapsed"


def test_off_records_that_it_was_not_asked(tmp_path):
    p = run_cli("report", _map(tmp_path), *FAST, "--gpu-timing", "off", "--json", "-q")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["gpu_timing"]["timed"] is False and doc["gpu_timing"]["reason"] == "not requested (--gpu-timing off)"
    assert all(r["gpu_time"] is None and r["gpu_ms_per_mp"] is None
               for s in doc["surfaces"] for r in s["results"])


def test_on_without_an_egl_device_fails_in_one_line(tmp_path):
    # glvnd finds no EGL vendor library: there is no device at all
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "none.json")}
    p = subprocess.run([sys.executable, "-m", "leanbake", "report", str(_map(tmp_path)), *FAST, "-q",
                        "--gpu-timing", "on"], capture_output=True, text=True, timeout=300, env=env)
    if p.returncode == 0:
        gpu.unavailable("this libEGL is not glvnd's: __EGL_VENDOR_LIBRARY_FILENAMES cannot hide the device")
    assert p.returncode == 1, p.stderr
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("leanbake: error: --gpu-timing on: "), p.stderr
    # auto on the same machine: no failure, the reason is in the report
    p = subprocess.run([sys.executable, "-m", "leanbake", "report", str(_map(tmp_path)), *FAST, "-q", "--json"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr
    rec = json.loads(p.stdout)["gpu_timing"]
    assert not rec["timed"] and "EGL" in rec["reason"]


def test_gpu_timing_bad_input_is_one_line(tmp_path):
    a = _map(tmp_path)
    for args, code in ((["--gpu-timing", "bogus"], 2), (["--gpu-timing", ""], 2), (["--gpu-timing", "ON"], 2),
                       (["--gpu-size", "12"], 1), (["--gpu-size", "0x64"], 1), (["--gpu-size", "axb"], 1),
                       (["--gpu-repeats", "3"], 1)):
        p = run_cli("report", a, *FAST, "-q", *args)
        assert p.returncode == code, (args, p.stderr)
        assert p.stderr.count("\n") == 1 and p.stderr.startswith("leanbake: error:"), p.stderr
        assert "Traceback" not in p.stderr


def _run_hanging(tmp_path, patch: str, *args, deadline="2"):
    """``leanbake ARGS`` in a subprocess whose GPU call ``patch`` never returns."""
    code = ("import runpy, sys, time, moderngl\n" + patch + "\n"
            "sys.argv = ['leanbake', *sys.argv[1:]]\nrunpy.run_module('leanbake', run_name='__main__')\n")
    env = {**os.environ, "LEANBAKE_GPU_DEADLINE": deadline}
    # a watchdog that never fired would show as the subprocess's TimeoutExpired
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=env, cwd=tmp_path)


@pytest.mark.gpu
def test_a_gpu_that_stops_answering_ends_the_report_in_one_line(tmp_path):
    """A driver call that never returns in the timed draws (here ``Context.finish``, which every
    draw waits on, made to sleep) ends the report after LEANBAKE_GPU_DEADLINE seconds: one
    line, exit 1, no report files and no temporary files."""
    _device()[1].release()   # a real device, or skip / fail under LEANBAKE_REQUIRE_GPU=1
    out = tmp_path / "rep"
    p = _run_hanging(tmp_path, "moderngl.Context.finish = lambda self: time.sleep(3600)",
                           "report", _map(tmp_path), *FAST, "--gpu-timing", "on", "--gpu-size", "32x32",
                           "-o", out, "-q")
    assert p.returncode == 1, p.stderr
    assert p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("leanbake: error: GPU time of ") and \
        "the GPU did not answer within 2 s (a hung driver?); stopped" in p.stderr, p.stderr
    assert not out.exists() or not any(out.iterdir())
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.png"]


def test_an_egl_device_that_never_opens_ends_in_one_line(tmp_path):
    """Opening the device is bounded too (no device needed: the open itself is made to hang)."""
    try:
        import moderngl  # noqa: F401
    except ImportError:
        gpu.unavailable("the gpu extra (moderngl) is not installed")
    p = _run_hanging(tmp_path, "moderngl.create_standalone_context = lambda **k: time.sleep(3600)",
                           "preview", _map(tmp_path), "--gpu", "-o", tmp_path / "p.png", "-q", deadline="1.5")
    assert p.returncode == 1, p.stderr
    assert p.stderr == ("leanbake: error: --gpu: opening the EGL device: the GPU did not answer within "
                        "1.5 s (a hung driver?); stopped\n"), p.stderr
    assert not (tmp_path / "p.png").exists()
    for bad in ("soon", "0", "inf"):
        p = _run_hanging(tmp_path, "", "preview", _map(tmp_path), "--gpu", "-o", tmp_path / "p.png", "-q",
                         deadline=bad)
        assert p.returncode == 1 and p.stderr.count("\n") == 1 and \
            p.stderr.startswith(f"leanbake: error: LEANBAKE_GPU_DEADLINE='{bad}': expected seconds > 0"), p.stderr
