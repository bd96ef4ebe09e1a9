"""The sample scene's output bytes, pinned while the package layout moves.

The restructure into subpackages must not change one byte of what ``build``
writes.  These hashes were taken from the sample scene built before the move.
Delete this file in the commit that changes the output bytes on purpose (a new
format default, a manifest field): it pins the move, not the formats.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from conftest import run_cli

REPO = Path(__file__).resolve().parent.parent

PINNED = {
    "godot/cloth_warp.lean.json": "5a80714ac590850d2940e28166fba57f0ef052de32b0af1ada0f97da169a02aa",
    "godot/cloth_warp.lean1.exr": "0ff6a714b578863f64b96a0b0bba8b93c421d1da2badd304fa78d364bb0acdfc",
    "godot/cloth_warp.lean2.exr": "29df7f38ef1c1fd5c1c2bff8b0b2e189760e80eac93bbfbdcc5cb037f66e7ebd",
    "godot/cloth_weft.lean.json": "783a76529af796fc8e607fce45009bc93905b5c60384af9749535fb6641ac2e4",
    "godot/cloth_weft.lean1.exr": "25c92d9ad46c5b26856a5fac2647991d986f3483930fbcc9d5dd39058be77a9c",
    "godot/cloth_weft.lean2.exr": "05aca7e8a23ba424951f8a979a5c1973371826bdaa76d144e413e0aea6b2b77d",
    "godot/river_flow.lean.json": "c61440efda4b90a60c1114f3e4feb74413bc877f49c748d5814a437406f70d92",
    "godot/river_flow.lean1.exr": "6bf3336e4532ce70efac969a7ff09b75d86cb76fadc84ea1422b748346ed0b9f",
    "godot/river_flow.lean2.exr": "9326963dd45ad454255a2cc73aea60fe5201d4d83bd169a824d0a20c148ce3ec",
    "godot/river_ripples.lean.json": "3ece460b31dede943d9e178571ff53d967afb2ce8bc6e0f14f0035b00fd46da8",
    "godot/river_ripples.lean1.exr": "c1589d1675627ccd5ff0a65309c8f4e5a47612a99132e86e7da8028414b0b09e",
    "godot/river_ripples.lean2.exr": "9b435cd3c1a5478bc7531c87aac4d7a3c065992d4dc64b8ff5913dddded3ddd8",
    "godot/rock.lean.json": "c02b3012a3f301acd4a1ee0b1bdd383b1250fee426336e2247fa6741f78f4724",
    "godot/rock.lean1.exr": "d41ec960da53328a956e473c7b9be16cae8df72839b0e6aa65107aa561c0198d",
    "godot/rock.lean2.exr": "5cde39919ed438c25e16ab72f1ac7280691440a21ba49a9cb51c48ee98cc28f4",
    "godot/terrain/ground.lean.json": "0cb8bc49855f024e99cdda0d4d67178d31306e07a657969e41c6e6c8587fc114",
    "godot/terrain/ground.lean1.exr": "29da67af14a1e93a1b35eb60302b072e2c6c3b6476c9e3b1a5512bbfd4f70c6e",
    "godot/terrain/ground.lean2.exr": "d64768b5a549815e1f3e09a9f062b3789d6ccf4a5195fe2c91b8dc5f4ff6a22d",
    "godot/water.mix.exr": "07c50b0c4dbed0c2e748807c7d53d8f69931b729fb316df1d8f3cf013983e661",
    "godot/water.mix.json": "f59fd992f257f5656978a4b5ce4dfa534c9c634363ff939d78d19fea4e54e302",
    "godot/water_chop.lean.json": "87ba80897db25457743617ec4ef9f0d59c71e0523866f581529aee245fbb5067",
    "godot/water_chop.lean1.exr": "c1589d1675627ccd5ff0a65309c8f4e5a47612a99132e86e7da8028414b0b09e",
    "godot/water_chop.lean2.exr": "9b435cd3c1a5478bc7531c87aac4d7a3c065992d4dc64b8ff5913dddded3ddd8",
    "godot/water_swell.lean.json": "05d191b9c4987cbe073107ff866273bde7622a522af4ab98b0b0a23860c66b24",
    "godot/water_swell.lean1.exr": "6bf3336e4532ce70efac969a7ff09b75d86cb76fadc84ea1422b748346ed0b9f",
    "godot/water_swell.lean2.exr": "9326963dd45ad454255a2cc73aea60fe5201d4d83bd169a824d0a20c148ce3ec",
    "leanbake-scene.json": "10926a2322284fafd31f78b94384dfee1f4996bc149d0d547009406a58c7d418",
    "unreal/cloth_warp.lean.json": "d542ee5e35f5b626377e8400c73a55a7a8b7528bb55b68ba6b22321aeb336f6d",
    "unreal/cloth_warp.lean1.dds": "84ff92c33631e456d8e3677953b164140a4cccc01774dbfaeb588ae387e9067c",
    "unreal/cloth_warp.lean2.dds": "cead6b9f4a1109b7562837c6a02867d420c7eca485092c4e57ebc1889c3fabe2",
    "unreal/cloth_weft.lean.json": "558023405d8c71c962f393234390655e702e3a76bc757192528d3da3388079d7",
    "unreal/cloth_weft.lean1.dds": "413d98aa5097f12b6ee720babecf54de34927e6744ab639d5e7dabc3f0988549",
    "unreal/cloth_weft.lean2.dds": "7b56294972f7052752e64c51a4ca4812e7eb698061ca6ec4c71c8de921591425",
    "unreal/river_flow.lean.json": "a0564d2848cce49af7ba0b91200d2e479ad5e06aafe8d9dc7312f69535fc8236",
    "unreal/river_flow.lean1.dds": "1bbc7ce14956657e1a3b7bf36e8270698a40d1d5710a23e2d2a2fc503460d530",
    "unreal/river_flow.lean2.dds": "91fbdfb8a258dbe50cedf7ca2d38540dfdfbcfe5f373995297bca991378fabd5",
    "unreal/river_ripples.lean.json": "7b97c662979db80ca1dae8e4ca5490a97239d12f6b72f4326af683a54380146a",
    "unreal/river_ripples.lean1.dds": "142caf347f8c4326bc4b44ad9e6f5ee8932ebbf46fb0898e27875785c717dba5",
    "unreal/river_ripples.lean2.dds": "9489975985637c7c392f64e2eaa661e936d7bd9c434b67ad800fe1b80ed1e2f5",
    "unreal/rock.lean.json": "0eaeb0cf322d702b3ad371d7f78da03e26647ff44010c2de0a6d292cb25a6abf",
    "unreal/rock.lean1.dds": "1e270faa16bbf3e98dcd4263ca717d3157cf6e6ed949fc07f641e6ef343b9624",
    "unreal/rock.lean2.dds": "dcf8b7ce99a47f588ded99b719a8fae325eae3e64ce2628908eb326a90261335",
    "unreal/terrain/ground.lean.json": "fbf361795504dddb23a026224aecda1698a81cf6f4eeb8600fb66856b9d3b0dc",
    "unreal/terrain/ground.lean1.dds": "fa01849de2d494d6b1d8bef76664e2a40ccc9911e2ce2e0bbdcbe41ab66f0a63",
    "unreal/terrain/ground.lean2.dds": "01adb0381e7cb2b48af6e3a4a150cf409297d84e3f45aa8268540b54bdc6d836",
    "unreal/water.mix.dds": "ac53920ce867c8ec2df08cf1d4865fc547a7ca3c674e23dcdc732f15fe945150",
    "unreal/water.mix.json": "f464a7d41b78788f93181cfd1eddaf08266d8f806e74e1f3aef045aeaa5e5f11",
    "unreal/water_chop.lean.json": "80ef22037f1c0cf9de5714c3e7ce891d8453762074c3cb9089414a960795df6a",
    "unreal/water_chop.lean1.dds": "142caf347f8c4326bc4b44ad9e6f5ee8932ebbf46fb0898e27875785c717dba5",
    "unreal/water_chop.lean2.dds": "9489975985637c7c392f64e2eaa661e936d7bd9c434b67ad800fe1b80ed1e2f5",
    "unreal/water_swell.lean.json": "0a54355233da59485926482597840c17f24a524d905bceaa14b46fe760525bea",
    "unreal/water_swell.lean1.dds": "1bbc7ce14956657e1a3b7bf36e8270698a40d1d5710a23e2d2a2fc503460d530",
    "unreal/water_swell.lean2.dds": "91fbdfb8a258dbe50cedf7ca2d38540dfdfbcfe5f373995297bca991378fabd5",
}


def test_sample_scene_bytes_are_unchanged(tmp_path):
    shutil.copytree(REPO / "sample_assets", tmp_path / "sample_assets")
    out = tmp_path / "build"
    run_cli("build", str(tmp_path / "sample_assets" / "scene.toml"), "-o", str(out), "--quiet", check=True)
    got = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
           for p in sorted(out.rglob("*")) if p.is_file() and p.name != ".leanbake.lock"}  # the lock is no output
    assert got == PINNED
