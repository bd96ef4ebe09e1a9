"""`leanbake shader`: the shader include of one bake, for one shading language."""

from __future__ import annotations

from pathlib import Path

import click

from leanbake import shaders
from leanbake.cli.util import INPUT_FILE, emit_json, json_option, user_errors
from leanbake.errors import BadInput
from leanbake.fileio import OutputSet, require_regular_file


@click.command()
@click.argument("manifest_path", metavar="MANIFEST", type=INPUT_FILE)
@click.option("--lang", required=True, metavar="LANG",
              help=f"Shading language: {', '.join([*shaders.LANGUAGES, *shaders.ALIASES])}.")
@click.option("--container", metavar="NAME",
              help="Decode this container's textures (exr, dds, ...) [dds if the bake has it, else the other].")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write to FILE (godot: the .gdshaderinc, and the ready .gdshader material beside it) "
                   "[stdout].")
@json_option
@user_errors
def shader(manifest_path, lang, container, output, as_json):
    """Write the shader include of the bake described by MANIFEST (.lean.json or .mix.json).

    The include samples and decodes that bake's textures (decode constants as
    literals) and provides leanbake_moments, leanbake_ndf, leanbake_ndf_lod,
    leanbake_specular and leanbake_specular_lod, with the same names and
    arguments in every language (see docs/shaders.md).
    """
    lang = shaders.language(lang)
    require_regular_file(manifest_path)
    doc, layers = shaders.load_with_layers(manifest_path)
    container = shaders.choose_container(doc, container)
    shaders.texture_files(manifest_path, doc, container, layers)  # BadInput for a missing one
    text = shaders.generate(doc, lang, container=container, layers=layers)
    written = []
    if output is None:
        if not as_json:
            click.echo(text, nl=False)
    else:
        out_path = Path(output)
        with OutputSet() as out:
            # -o may not name the bake it describes (any container's texture, a mixture's layers)
            out.read_only(*shaders.bake_files(manifest_path, doc, layers))
            out.write_text(out_path, text)
            written.append(str(out_path))
            if lang == "godot":
                material = out_path.with_suffix(".gdshader")
                if material == out_path:
                    raise BadInput(f"{output}: name the Godot include .gdshaderinc (the material is .gdshader)")
                out.write_text(material, shaders.godot_material(doc, out_path.name, container=container,
                                                                layers=layers))
                written.append(str(material))
    if as_json:  # without -o the include itself is the result: its text is "code"
        emit_json({"ok": True, "lang": lang, "container": container, "files": written,
                   **({"code": text} if output is None else {})})
