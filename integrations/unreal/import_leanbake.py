"""Import leanbake bakes into an Unreal Editor project (Editor Python, UE 5.1 or later).

Run it from the editor's Python console or command line::

    py "integrations/unreal/import_leanbake.py" "D:/bakes/out" /Game/Leanbake

It imports every leanbake manifest (``*.lean.json``, ``*.mix.json``) under
the folder: each DDS texture the manifest lists, with sRGB off, Mip Gen
Settings = LeaveExistingMips (the file's own LEAN mips are kept), the
compression setting the manifest's ``engine_precision`` names (TC_HDR for
DDS float16 and unorm16, TC_HDR_F32 for DDS float32; without that record,
from the DXGI format) and the address mode of the bake's edge mode (wrap or
clamp).  For a LEAN pair with a generated HLSL include (``NAME.leanbake.ush``,
listed in the manifest's ``shaders``) it also creates a material ``M_NAME``
whose Custom node calls ``leanbake_ndf`` from that include.

API names are those of the Unreal Engine 5.1 Python API (``unreal.AssetImportTask``,
``AssetToolsHelpers``, ``EditorAssetLibrary``, ``MaterialEditingLibrary``,
``MaterialExpressionCustom``, ``TextureCompressionSettings.TC_HDR_F32``,
which 5.0 does not have).  The tests run this script against a stub ``unreal``
module that records the calls; it has not been run in an Unreal Editor here.

The Custom node includes ``/Project/Leanbake/NAME.leanbake.ush``: copy the
``.ush`` files to a folder your project maps to the virtual shader path
``/Project`` (``AddShaderSourceDirectoryMapping`` in a project module), or
pass another virtual root as the third argument.
"""

from __future__ import annotations

import json
import os
import sys

import unreal

SUFFIXES = (".lean.json", ".mix.json")
#: DXGI format -> compression setting that keeps it (float32 needs TC_HDR_F32; the rest TC_HDR, half).
COMPRESSION_BY_DXGI = {2: "TC_HDR_F32", 10: "TC_HDR", 11: "TC_HDR"}
DEFAULT_SHININESS = 1000.0


def find_manifests(folder: str) -> list[str]:
    """Every leanbake manifest under ``folder`` (regular files only), sorted."""
    found = []
    for root, _dirs, files in os.walk(folder):
        for f in files:
            path = os.path.join(root, f)
            if f.endswith(SUFFIXES) and os.path.isfile(path) and not os.path.islink(path):
                found.append(path)
    return sorted(found)


def load_manifest(path: str) -> dict | None:
    """The manifest, or None (with a warning) if it is not a leanbake manifest."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError) as e:
        unreal.log_warning(f"leanbake: {path}: cannot read: {e}")
        return None
    if not isinstance(doc, dict) or doc.get("format") != "leanbake-manifest":
        unreal.log_warning(f"leanbake: {path}: not a leanbake manifest, skipped")
        return None
    return doc


def _inside(base: str, rel: str) -> str | None:
    """``base/rel`` if it stays inside ``base`` and is a regular file, else None."""
    path = os.path.realpath(os.path.join(base, rel))
    if os.path.commonpath([path, os.path.realpath(base)]) != os.path.realpath(base) or not os.path.isfile(path):
        return None
    return path


def texture_settings(doc: dict, tex: dict) -> dict:
    """The import settings of one texture: compression, address mode."""
    engine = doc.get("engine_precision") or {}
    settings = engine.get("settings", {}) if engine.get("engine") == "unreal" else {}
    compression = settings.get("compression_settings") or \
        COMPRESSION_BY_DXGI.get(tex["pixel_format"].get("dxgi_format"), "TC_HDR")
    address = "TA_WRAP" if doc["conventions"]["edge"] == "wrap" else "TA_CLAMP"
    return {"compression": compression, "address": address}


def asset_name(file_name: str) -> str:
    """``rock.lean1.dds`` -> ``rock_lean1`` (asset names take no dots)."""
    return file_name.rsplit(".", 1)[0].replace(".", "_")


def import_textures(manifest_path: str, doc: dict, destination: str) -> dict[str, object]:
    """Import a manifest's DDS textures; returns role -> the imported Texture2D."""
    base = os.path.dirname(manifest_path)
    tasks, roles = [], []
    for tex in doc["textures"]:
        if tex["container"] != "dds":
            continue
        path = _inside(base, tex["path"])
        if path is None:
            unreal.log_warning(f"leanbake: {manifest_path}: {tex['path']} missing or outside the folder, skipped")
            continue
        task = unreal.AssetImportTask()
        task.set_editor_property("filename", path)
        task.set_editor_property("destination_path", destination)
        task.set_editor_property("destination_name", asset_name(os.path.basename(tex["path"])))
        task.set_editor_property("automated", True)
        task.set_editor_property("replace_existing", True)
        task.set_editor_property("save", False)
        tasks.append(task)
        roles.append(tex)
    if not tasks:
        return {}
    unreal.AssetToolsHelpers.get_asset_tools().import_asset_tasks(tasks)
    imported = {}
    for task, tex in zip(tasks, roles):
        paths = task.get_editor_property("imported_object_paths")
        if not paths:
            unreal.log_error(f"leanbake: {tex['path']} was not imported")
            continue
        texture = unreal.EditorAssetLibrary.load_asset(paths[0])
        s = texture_settings(doc, tex)
        texture.set_editor_property("srgb", False)
        texture.set_editor_property("compression_settings", getattr(unreal.TextureCompressionSettings, s["compression"]))
        texture.set_editor_property("mip_gen_settings", unreal.TextureMipGenSettings.TMGS_LEAVE_EXISTING_MIPS)
        texture.set_editor_property("address_x", getattr(unreal.TextureAddress, s["address"]))
        texture.set_editor_property("address_y", getattr(unreal.TextureAddress, s["address"]))
        unreal.EditorAssetLibrary.save_asset(paths[0])
        imported[tex["role"]] = texture
    return imported


def ush_include(doc: dict) -> str | None:
    """The manifest's generated ``.ush`` include (file name), if it lists one."""
    for rec in doc.get("shaders", []):
        path = rec["path"] if isinstance(rec, dict) else str(rec)
        if path.endswith(".leanbake.ush"):
            return os.path.basename(path)
    return None


def create_material(doc: dict, textures: dict, destination: str, include_root: str):
    """A material ``M_NAME`` whose Custom node returns leanbake_ndf(lean1, lean2, sampler, uv, h, s).

    h (tangent space) and s are material parameters (HalfVector, Shininess);
    the node drives Emissive Color so the lobe can be seen; wire it into your
    own lighting as needed.
    """
    include = ush_include(doc)
    if include is None or {"lean1", "lean2"} - set(textures):
        return None
    mel = unreal.MaterialEditingLibrary
    tools = unreal.AssetToolsHelpers.get_asset_tools()
    material = tools.create_asset(f"M_{doc['name']}", destination, unreal.Material, unreal.MaterialFactoryNew())
    nodes = {}
    for k, role in enumerate(("lean1", "lean2")):
        node = mel.create_material_expression(material, unreal.MaterialExpressionTextureObject, -800, 200 * k)
        node.set_editor_property("texture", textures[role])
        nodes[role] = node
    nodes["uv"] = mel.create_material_expression(material, unreal.MaterialExpressionTextureCoordinate, -800, 400)
    h = mel.create_material_expression(material, unreal.MaterialExpressionVectorParameter, -800, 600)
    h.set_editor_property("parameter_name", "HalfVector")
    h.set_editor_property("default_value", unreal.LinearColor(0.0, 0.0, 1.0, 0.0))
    nodes["h"] = h
    s = mel.create_material_expression(material, unreal.MaterialExpressionScalarParameter, -800, 800)
    s.set_editor_property("parameter_name", "Shininess")
    s.set_editor_property("default_value", float((doc.get("shininess") or {}).get("requested", DEFAULT_SHININESS)))
    nodes["s"] = s
    custom = mel.create_material_expression(material, unreal.MaterialExpressionCustom, -400, 0)
    custom.set_editor_property("include_file_paths", [f"{include_root.rstrip('/')}/{include}"])
    custom.set_editor_property("code", "return leanbake_ndf(lean1, lean2, lean1Sampler, uv, h.xyz, s);")
    custom.set_editor_property("output_type", unreal.CustomMaterialOutputType.CMOT_FLOAT1)
    inputs = []
    for name in ("lean1", "lean2", "uv", "h", "s"):
        ci = unreal.CustomInput()
        ci.set_editor_property("input_name", name)
        inputs.append(ci)
    custom.set_editor_property("inputs", inputs)
    for name in ("lean1", "lean2", "uv", "h", "s"):
        mel.connect_material_expressions(nodes[name], "", custom, name)
    mel.connect_material_property(custom, "", unreal.MaterialProperty.MP_EMISSIVE_COLOR)
    mel.recompile_material(material)
    unreal.EditorAssetLibrary.save_asset(f"{destination}/M_{doc['name']}")
    return material


def import_folder(folder: str, destination: str = "/Game/Leanbake",
                  include_root: str = "/Project/Leanbake") -> dict:
    """Import every leanbake manifest under ``folder``; returns name -> {textures, material}."""
    done = {}
    for path in find_manifests(folder):
        doc = load_manifest(path)
        if doc is None:
            continue
        textures = import_textures(path, doc, destination)
        material = create_material(doc, textures, destination, include_root) if doc["kind"] != "mixture" else None
        done[doc["name"]] = {"textures": textures, "material": material}
        unreal.log(f"leanbake: {doc['name']}: {len(textures)} textures" + (", material" if material else ""))
    return done


if __name__ == "__main__":
    if len(sys.argv) < 2:
        unreal.log_error("usage: import_leanbake.py FOLDER [/Game/Destination] [/Project/Virtual/Shader/Root]")
    else:
        import_folder(*sys.argv[1:4])
