"""Precision per engine for the sample maps: what each engine stores and the s it holds.

Run from the repository root: .venv/bin/python tools/engine_precision_table.py (prints the
Markdown table of docs/engines.md)."""
import json, subprocess, sys, tempfile
from pathlib import Path
maps = [("rock_height.png", ["--kind", "height", "--height-scale", "8"]),
        ("pebbles_normal.png", ["--kind", "normal"]),
        ("water_a_height.png", ["--height-scale", "16"]),
        ("water_b_height.png", ["--height-scale", "5"]),
        ("cloth_warp_height.png", ["--height-scale", "6"])]
cases = [("godot", "float16"), ("godot", "float32"), ("godot", "unorm16"),
         ("unreal", "float16"), ("unreal", "float32"), ("unreal", "unorm16"),
         ("unity", "float16"), ("unity", "float32")]
tmp = Path(tempfile.mkdtemp())
print("| map | " + " | ".join(f"{e} DDS {f}" for e, f in cases) + " |")
print("|---|" + "---|" * len(cases))
for m, args in maps:
    row = []
    for engine, fmt in cases:
        out = tmp / f"{m}-{engine}-{fmt}"
        subprocess.run([sys.executable, "-m", "leanbake", "bake", f"sample_assets/{m}", "-o", str(out), "-q",
                        "--preset", engine, "--dds-format", fmt, *args], check=True)
        doc = json.loads(next(out.glob("*.lean.json")).read_text())
        e = doc["engine_precision"]
        f = doc["precision"]["dds"]["max_safe_shininess"]
        s = e["max_safe_shininess"]
        row.append(f"{s:.3g}" + ("" if e["stored_as"] == "file" else f" (file {f:.3g})"))
    print(f"| {m} | " + " | ".join(row) + " |")
