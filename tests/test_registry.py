"""Every container and pixel format of the registry, end to end.

The test walks :mod:`leanbake.formats.registry`, so a new entry is covered
without a new test: each pixel format bakes, its files start with the
container's magic, read back to the manifest's level count and size, decode
to the float64 moments within each channel's recorded ``max_error``, are
named by ``info`` and pass ``check``.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import height_png
from leanbake.core import pipeline
from leanbake.formats import info, manifest, registry
from leanbake.options import BakeOptions
from leanbake.scene import check
from leanref import decode_manifest, error_vector, ref_levels, ref_moments, ref_slopes

FORMATS = [pf.key for pf in registry.PIXEL_FORMATS]


@pytest.mark.parametrize("key", FORMATS)
def test_every_pixel_format_round_trips(tmp_path, key):
    pf = registry.by_key(key)
    box = registry.CONTAINERS[pf.container]
    rng = np.random.default_rng(7)
    h = rng.random((24, 40))
    src = height_png(tmp_path / "h.png", h)
    opts = BakeOptions(height_scale=2.0, formats=(pf.container,), **{box.option: pf.name})
    doc = pipeline.bake(src, tmp_path / "out", opts)
    mpath = tmp_path / "out" / "h.lean.json"
    assert [t["container"] for t in doc["textures"]] == [pf.container] * 2
    for tex in doc["textures"]:
        path = mpath.parent / tex["path"]
        assert path.suffix == box.extension
        assert path.read_bytes()[:len(box.magic)] == box.magic
        assert registry.sniff(path) is box
        assert box.header(path) == (pf.name, 40, 24, 6)
        levels = registry.read_levels(path, pf.container)
        assert [lv.shape for lv in levels] == [(max(1, 24 >> k), max(1, 40 >> k), 4) for k in range(6)]
        d = info.describe_file(path)
        assert d["container"] == pf.container and d["width"] == 40 and d["height"] == 24
    # Decoded from the manifest by the independent reader, against an independent float64 bake.
    heights = np.rint(np.clip(h, 0, 1) * 65535) / 65535
    expect = ref_levels(ref_moments(ref_slopes(heights, 2.0)))
    got = decode_manifest(mpath)[pf.container]
    bound = error_vector(got["error"])
    for g, e in zip(got["levels"], expect, strict=True):
        assert np.all(np.abs(g - e) <= bound * (1 + 1e-9) + 1e-12)
    assert info.describe_file(mpath)["container"] == "manifest"
    rep = check.check(mpath)
    assert rep.problems == [], rep.problems


def test_registry_facts_are_consistent():
    """Labels and keys are unique; every pixel format's encoding exists; options list every format."""
    from leanbake.core.encoding import ENCODINGS
    from leanbake.options import OPTION_FIELDS
    assert len({pf.label for pf in registry.PIXEL_FORMATS}) == len(registry.PIXEL_FORMATS)
    assert len({pf.key for pf in registry.PIXEL_FORMATS}) == len(registry.PIXEL_FORMATS)
    assert all(pf.encoding in ENCODINGS for pf in registry.PIXEL_FORMATS)
    for c in registry.CONTAINERS.values():
        assert OPTION_FIELDS[c.option].metadata["choices"] == c.choices
        assert c.choices == tuple(c.pixel_formats) + ((registry.AUTO,) if c.auto else ())
        assert c.auto is None or all(name in c.pixel_formats for name in c.auto)
        assert c.default_format in c.pixel_formats
    assert OPTION_FIELDS["formats"].metadata["choices"] == tuple(registry.CONTAINERS)
    assert manifest.SUFFIX in manifest.SUFFIXES
