"""`leanbake report` end to end: outputs, formats, one-line errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import OpenImageIO as oiio
import pytest

from conftest import height_png, run_cli

FAST = ["--max-texels", "16", "--footprint-budget", "1024", "--points", "12", "--shade-pixels", "4096",
        "--max-rounds", "0", "--repeats", "1"]


def _maps(tmp_path, rng):
    y, x = np.mgrid[0:32, 0:32]
    a = height_png(tmp_path / "a.png", 0.5 + 0.5 * np.sin(2 * np.pi * (2 * x + y) / 32))
    b = height_png(tmp_path / "b.png", rng.random((32, 32)))
    return a, b


def test_report_writes_table_json_csv_and_plots(tmp_path, rng):
    a, b = _maps(tmp_path, rng)
    out = tmp_path / "rep"
    p = run_cli("report", a, b, "--height-scales", "3,1", "--layer", a, b, "-s", "1000", "-s", "64",
                "-o", out, "-q", *FAST)
    assert p.returncode == 0, p.stderr
    # with no growth round allowed, the only stderr lines are the warnings naming unconverged figures
    assert all(line.startswith("leanbake: warning: ") and "_coarse = " in line and "at the cap" in line
               for line in p.stderr.splitlines()), p.stderr
    assert "| LEAN |" in p.stdout and "| LEAN mixture exact |" in p.stdout
    assert "Single-Gaussian floor" in p.stdout
    doc = json.loads((out / "report.json").read_text())
    assert [s["name"] for s in doc["surfaces"]] == ["a", "b", "a+b"]
    single = {(r["technique"], r["encoding"], r["shininess"]) for r in doc["surfaces"][0]["results"]}
    assert len(single) == 5 * 4 * 2
    layered = {r["technique"] for r in doc["surfaces"][2]["results"]}
    assert {"per-frame", "mixture-exact", "mixture-approx"} <= layered
    for r in doc["surfaces"][0]["results"]:
        assert len(r["lobe_levels"]) == 6 and r["shade_ms_per_mp"] > 0
        assert len(r["lobe_levels_ci95"]) == 6 and r["lobe_coarse_ci95"] >= 0
        assert r["pixel_costs"]["fetches"] >= 1 and r["pixel_costs"]["alu"] > 10
    lean = next(r for r in doc["surfaces"][0]["results"] if r["technique"] == "lean")
    plain = next(r for r in doc["surfaces"][0]["results"] if r["technique"] == "plain")
    assert lean["bytes_per_texel"] == 2 * plain["bytes_per_texel"]
    # 2 LEAN textures x 4 channels x 2 bytes x (1 + 1/4 + ... ) for 32x32 half
    assert lean["bytes_per_texel"] == 16 * sum(4 ** -k for k in range(6))
    rows = list(csv.DictReader((out / "report.csv").open()))
    assert len(rows) == sum(len(s["results"]) for s in doc["surfaces"]) * (6 + 2)
    assert all(row["lobe_rmse_ci95"] != "" for row in rows)
    assert " ± " in (out / "report.md").read_text()
    for name in ("error_vs_cost.png", "error_vs_level.png"):
        img = oiio.ImageInput.open(str(out / name))
        assert img is not None and img.spec().width > 300
        img.close()


def test_report_json_on_stdout(tmp_path, rng):
    a, _ = _maps(tmp_path, rng)
    p = run_cli("report", a, "-s", "500", "--json", "-q", *FAST)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["ok"] is True and doc["settings"]["shininess"] == [500.0]
    assert set(doc["metrics"]) >= {"lobe", "mean", "cov", "floor"}


def test_report_bad_input_is_one_line(tmp_path, rng):
    a, b = _maps(tmp_path, rng)
    cases = [
        [tmp_path / "missing.png"],
        [a, "-s", "-5"],
        [a, b, "--height-scales", "1"],
        [a, "--layer", a, b],
        [a, "--layer", a, a, "--layer-weights", "1,x"],
        [a, "--points", "0"],
        [a, "--points", "-3"],
        [a, "--max-points", "0"],
        [a, "-s", "0"],
        [a, "-s", "nan"],
        [a, "-s", "inf"],
        [a, "--ci-target", "0"],
        [a, "--ci-target", "1"],
        [a, "--ci-target", "1.5"],
        [a, "--ci-target", "nan"],
        [a, "--repeats", "0"],
    ]
    for args in cases:
        p = run_cli("report", *FAST, "-q", *args)
        assert p.returncode == 1, (args, p.stderr)
        assert p.stderr.count("\n") == 1 and p.stderr.startswith("leanbake: error:"), p.stderr
        assert "Traceback" not in p.stderr


def test_report_of_a_1x1_map(tmp_path):
    """A 1x1 map has one level and one slope: every technique's lobe is that texel's own lobe
    (exact up to rounding), and the shaders are timed on level 0, the only level."""
    one = height_png(tmp_path / "one.png", np.full((1, 1), 0.3))
    p = run_cli("report", one, "--json", "-q", "--gpu-timing", "off", *FAST)
    assert p.returncode == 0, p.stderr
    (surface,) = json.loads(p.stdout)["surfaces"]
    assert (surface["width"], surface["height"], len(surface["levels"])) == (1, 1, 1)
    for r in surface["results"]:
        assert r["lobe_overall"] < 1e-12 and r["mean_overall"] == r["cov_overall"] == 0, r["technique"]
        assert 0 < r["shade_time"]["median"] < float("inf")


def test_options_past_the_memory_or_work_limits_are_refused_in_one_line_before_any_work(tmp_path, rng):
    """report's sample and timing options and preview's size options are checked against the
    memory budget (and the work limits) up front: one line naming the option and the limit, exit 1,
    JSON with --json; they once allocated without bound (186 TiB: a traceback; 19 GiB; 5 GB)."""
    a, _ = _maps(tmp_path, rng)
    report = ["report", a, "--gpu-timing", "off"]
    cases = [
        (report + ["--points", "100000000000"], "--points 100000000000", "GiB limit"),
        (report + ["--points", "10000000"], "--points 10000000", "GiB limit"),
        (report + ["--points", "1000000", "--max-points", "1000000"], "--points 1000000", "GiB limit"),
        (report + ["--shade-pixels", "100000000"], "--shade-pixels 100000000", "GiB limit"),
        (report + ["--repeats", "1000000000"], "--repeats 1000000000", "limit of"),
        (["preview", a, "-o", tmp_path / "p.png", "--width", "4096", "--height", "4096", "--supersample", "64"],
         "--width 4096 --height 4096", "GiB limit"),
        (["preview", a, "-o", tmp_path / "p.png", "--width", "2048", "--height", "2048", "--supersample", "64"],
         "--supersample 64", "limit of"),
    ]
    for args, option, limit in cases:
        for as_json in (False, True):
            p = run_cli(*args, "-q", *(["--json"] if as_json else []))
            assert p.returncode == 1, (args, p.stderr)
            assert p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
            line = json.loads(p.stderr)["error"] if as_json else p.stderr
            assert as_json or line.startswith("leanbake: error:"), line
            assert option in line and limit in line, line
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("allocate, words", [(lambda: np.empty((1 << 30, 1 << 20)), "Unable to allocate"),
                                             (lambda: (_ for _ in ()).throw(MemoryError()), "an allocation failed")],
                         ids=["numpy-8-PiB", "bare-MemoryError"])
def test_an_allocation_that_fails_is_one_line_not_a_traceback(allocate, words):
    """A MemoryError anywhere in a command is one line, exit 1: numpy's names the size, Python's
    own (a list or bytes too big) has no message and gets one."""
    import click
    from click.testing import CliRunner

    from leanbake.cli.util import json_option, user_errors

    @click.command()
    @json_option
    @user_errors
    def huge(as_json):
        allocate()

    for args in ([], ["--json"]):
        res = CliRunner().invoke(huge, args)
        assert res.exit_code == 1 and "Traceback" not in res.output, res.output
        assert f"out of memory: {words}" in res.output, res.output


def test_report_outputs_are_staged_never_written_through_a_fifo_or_a_symlink(tmp_path):
    """``report -o DIR``: a FIFO where report.csv goes is refused in one line (it used to block
    forever), the other files as they were; a symlink where report.md goes is replaced, and the
    file it pointed to, outside DIR, keeps its bytes."""
    import os

    src = height_png(tmp_path / "a.png", np.random.default_rng(4).random((16, 16)))
    fast = [*FAST, "--gpu-timing", "off", "-q"]
    fifo_dir, link_dir = tmp_path / "fifo", tmp_path / "link"
    for d in (fifo_dir, link_dir):
        d.mkdir()
    (fifo_dir / "report.json").write_text("earlier\n")
    os.mkfifo(fifo_dir / "report.csv")
    p = run_cli("report", src, "-o", fifo_dir, *fast)
    assert p.returncode == 1 and p.stderr.splitlines()[-1] == (
        f"leanbake: error: {fifo_dir / 'report.csv'}: is a FIFO (named pipe), not a regular file; not replaced")
    assert sorted(os.listdir(fifo_dir)) == ["report.csv", "report.json"]
    assert (fifo_dir / "report.json").read_text() == "earlier\n"
    victim = tmp_path / "victim.md"
    victim.write_text("keep me\n")
    (link_dir / "report.md").symlink_to(victim)
    p = run_cli("report", src, "-o", link_dir, *fast)
    assert p.returncode == 0, p.stderr
    assert victim.read_text() == "keep me\n"
    assert not (link_dir / "report.md").is_symlink() and (link_dir / "report.md").read_text().startswith("#")


def test_sample_growth_stops_at_the_memory_budget(monkeypatch, rng):
    """Growth rounds count the memory budget as a cap: the sample never outgrows it."""
    from leanbake.evaluation import limits, sampling, techniques
    from leanbake.options import BakeOptions

    surface = techniques.Surface("r", rng.normal(0, 0.3, (32, 32, 2)))
    plan = dict(points=12, max_points=1536, max_texels=16, footprint_budget=1024)
    texels, groups = sampling.initial_plan(32, 32, **plan)
    budget = 2 * sampling.evaluation_bytes(texels, groups, 1)
    monkeypatch.setattr(limits, "MEMORY_BUDGET", budget)
    acc, _, bad, _ = sampling.converge(surface, [1000.0], BakeOptions(), ["exr-half"], ci_target=1e-6,
                                       max_rounds=6, seed=0, **plan)
    grown = sampling.evaluation_bytes([lv.sample.texels for lv in acc.levels], [lv.groups for lv in acc.levels], 1)
    assert acc.round > 1 and bad and budget / 2 < grown <= budget
