"""A stub of the Unreal Editor ``unreal`` Python module that records every call.

It holds only the names integrations/unreal/import_leanbake.py uses, each as
the Unreal Engine 5.1 Python API documents it (class names, enum members and
the editor property names of each class), and refuses anything else: an
unknown attribute or editor property raises, so the stub is the list of API
names the script assumes.
"""

from __future__ import annotations

import types


class Recorder:
    def __init__(self):
        self.calls: list[tuple] = []
        self.imported: dict[str, "Texture2D"] = {}
        self.saved: list[str] = []


class _Enum:
    def __init__(self, cls, name):
        self.cls, self.name = cls, name

    def __repr__(self):
        return f"{self.cls}.{self.name}"


def _enum(cls_name: str, members: tuple[str, ...]):
    return type(cls_name, (), {m: _Enum(cls_name, m) for m in members})


class _Object:
    """An object with editor properties: only the documented names are accepted."""
    PROPERTIES: tuple[str, ...] = ()

    def __init__(self):
        self.props = {}

    def set_editor_property(self, name, value):
        if name not in self.PROPERTIES:
            raise AttributeError(f"{type(self).__name__} has no editor property {name!r}")
        self.props[name] = value

    def get_editor_property(self, name):
        if name not in self.PROPERTIES:
            raise AttributeError(f"{type(self).__name__} has no editor property {name!r}")
        return self.props.get(name)


def make(recorder: Recorder) -> types.ModuleType:
    """A fresh ``unreal`` module bound to ``recorder``."""
    m = types.ModuleType("unreal")

    class AssetImportTask(_Object):
        PROPERTIES = ("filename", "destination_path", "destination_name", "automated", "replace_existing",
                      "save", "imported_object_paths")

    class Texture2D(_Object):
        PROPERTIES = ("srgb", "compression_settings", "mip_gen_settings", "address_x", "address_y")

        def __init__(self, path):
            super().__init__()
            self.path = path

    class Material(_Object):
        PROPERTIES = ()

        def __init__(self, name):
            super().__init__()
            self.name = name

    class MaterialFactoryNew:
        pass

    class _Expression(_Object):
        def __init__(self, kind, x, y):
            super().__init__()
            self.kind, self.x, self.y = kind, x, y

    class MaterialExpressionTextureObject(_Expression):
        PROPERTIES = ("texture",)

    class MaterialExpressionTextureCoordinate(_Expression):
        PROPERTIES = ("coordinate_index",)

    class MaterialExpressionVectorParameter(_Expression):
        PROPERTIES = ("parameter_name", "default_value")

    class MaterialExpressionScalarParameter(_Expression):
        PROPERTIES = ("parameter_name", "default_value")

    class MaterialExpressionCustom(_Expression):
        PROPERTIES = ("code", "inputs", "output_type", "include_file_paths", "additional_defines",
                      "additional_outputs", "description")

    class CustomInput(_Object):
        PROPERTIES = ("input_name", "input")

    class LinearColor:
        def __init__(self, r, g, b, a):
            self.rgba = (r, g, b, a)

    class _AssetTools:
        def import_asset_tasks(self, tasks):
            recorder.calls.append(("import_asset_tasks", len(tasks)))
            for t in tasks:
                path = f"{t.props['destination_path']}/{t.props['destination_name']}"
                recorder.imported[path] = Texture2D(path)
                t.props["imported_object_paths"] = [path]

        def create_asset(self, name, path, cls, factory):
            assert cls is Material and isinstance(factory, MaterialFactoryNew)
            recorder.calls.append(("create_asset", name, path))
            mat = Material(name)
            mat.expressions, mat.links, mat.outputs = [], [], []
            return mat

    class AssetToolsHelpers:
        @staticmethod
        def get_asset_tools():
            return _AssetTools()

    class EditorAssetLibrary:
        @staticmethod
        def load_asset(path):
            return recorder.imported[path]

        @staticmethod
        def save_asset(path):
            recorder.saved.append(path)
            return True

    class MaterialEditingLibrary:
        @staticmethod
        def create_material_expression(material, cls, x, y):
            node = cls(cls.__name__, x, y)
            material.expressions.append(node)
            return node

        @staticmethod
        def connect_material_expressions(a, a_out, b, b_in):
            names = [ci.props["input_name"] for ci in b.props.get("inputs", [])]
            if b_in not in names:
                raise ValueError(f"{b.kind} has no input {b_in!r}")
            recorder.calls.append(("connect", a.kind, b_in))
            return True

        @staticmethod
        def connect_material_property(node, out, prop):
            recorder.calls.append(("connect_property", node.kind, prop.name))
            return True

        @staticmethod
        def recompile_material(material):
            recorder.calls.append(("recompile", material.name))

    for name, obj in dict(locals()).items():
        if not name.startswith("_") and name not in ("m", "recorder"):
            setattr(m, name, obj)
    m.TextureCompressionSettings = _enum("TextureCompressionSettings",
                                         ("TC_DEFAULT", "TC_NORMALMAP", "TC_HDR", "TC_HDR_COMPRESSED",
                                          "TC_HALF_FLOAT", "TC_SINGLE_FLOAT", "TC_HDR_F32"))
    m.TextureMipGenSettings = _enum("TextureMipGenSettings", ("TMGS_FROM_TEXTURE_GROUP", "TMGS_LEAVE_EXISTING_MIPS",
                                                              "TMGS_NO_MIPMAPS"))
    m.TextureAddress = _enum("TextureAddress", ("TA_WRAP", "TA_CLAMP", "TA_MIRROR"))
    m.CustomMaterialOutputType = _enum("CustomMaterialOutputType", ("CMOT_FLOAT1", "CMOT_FLOAT2", "CMOT_FLOAT3",
                                                                    "CMOT_FLOAT4"))
    m.MaterialProperty = _enum("MaterialProperty", ("MP_EMISSIVE_COLOR", "MP_BASE_COLOR", "MP_NORMAL"))
    m.log = lambda msg: recorder.calls.append(("log", msg))
    m.log_warning = lambda msg: recorder.calls.append(("warning", msg))
    m.log_error = lambda msg: recorder.calls.append(("error", msg))
    return m
