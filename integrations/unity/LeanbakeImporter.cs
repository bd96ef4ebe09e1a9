// leanbake: import settings for the textures a leanbake manifest lists (Unity Editor script).
//
// Put this file in an Editor folder of the project (Assets/Editor/LeanbakeImporter.cs) and the
// bake's output folder (textures + NAME.lean.json / NAME.mix.json) anywhere under Assets/.
// For every texture a manifest in the same folder lists, it sets:
//   * DDS (IHVImageFormatImporter: the file's texels and mips are kept as they are):
//     trilinear filtering, the wrap mode of the bake's edge mode (wrap -> Repeat,
//     clamp -> Clamp), not readable, no mipmap streaming;
//   * EXR (TextureImporter; Unity regenerates its mips from level 0): sRGB off, default
//     texture type (never Normal map), uncompressed, the same wrap mode.
// LEAN data is linear: never sRGB, never a normal-map texture type.
//
// API names: UnityEditor.AssetPostprocessor.OnPreprocessAsset/OnPreprocessTexture,
// IHVImageFormatImporter (filterMode, wrapMode, isReadable, streamingMipmaps),
// TextureImporter (sRGBTexture, textureType, textureCompression, wrapMode, filterMode),
// UnityEngine.JsonUtility.  Compiled in leanbake's tests against small stubs of these
// types with mono's mcs; it has not been run in Unity.
using System;
using System.IO;
using UnityEditor;
using UnityEngine;

namespace Leanbake
{
    [Serializable]
    public class LeanbakeTexture
    {
        public string role;
        public string path;
        public string container;
    }

    [Serializable]
    public class LeanbakeConventions
    {
        public string edge;
        public string normal_y;
    }

    [Serializable]
    public class LeanbakeManifest
    {
        public string format;
        public string name;
        public string kind;
        public LeanbakeConventions conventions;
        public LeanbakeTexture[] textures;
    }

    public class LeanbakeImporter : AssetPostprocessor
    {
        static readonly string[] Suffixes = { ".lean.json", ".mix.json" };

        // The manifest in the asset's folder that lists the asset, or null.
        public static LeanbakeManifest FindManifest(string assetPath)
        {
            string dir = Path.GetDirectoryName(assetPath);
            string file = Path.GetFileName(assetPath);
            if (string.IsNullOrEmpty(dir) || !Directory.Exists(dir))
                return null;
            foreach (string candidate in Directory.GetFiles(dir))
            {
                bool isManifest = false;
                foreach (string s in Suffixes)
                    isManifest |= candidate.EndsWith(s, StringComparison.Ordinal);
                if (!isManifest)
                    continue;
                LeanbakeManifest m;
                try
                {
                    m = JsonUtility.FromJson<LeanbakeManifest>(File.ReadAllText(candidate));
                }
                catch (Exception e)
                {
                    Debug.LogWarning("leanbake: " + candidate + ": cannot read: " + e.Message);
                    continue;
                }
                if (m == null || m.format != "leanbake-manifest" || m.textures == null)
                    continue;
                foreach (LeanbakeTexture t in m.textures)
                    if (t != null && t.path == file)
                        return m;
            }
            return null;
        }

        public static TextureWrapMode WrapMode(LeanbakeManifest m)
        {
            return m.conventions != null && m.conventions.edge == "clamp" ? TextureWrapMode.Clamp : TextureWrapMode.Repeat;
        }

        // DDS files: the IHV importer keeps the file's own LEAN mips.
        void OnPreprocessAsset()
        {
            IHVImageFormatImporter ihv = assetImporter as IHVImageFormatImporter;
            if (ihv == null)
                return;
            LeanbakeManifest m = FindManifest(assetPath);
            if (m == null)
                return;
            ihv.filterMode = FilterMode.Trilinear;
            ihv.wrapMode = WrapMode(m);
            ihv.isReadable = false;
            ihv.streamingMipmaps = false;
            Debug.Log("leanbake: " + assetPath + " (" + m.name + "): IHV import, file mips kept");
        }

        // EXR files: linear data, no normal-map handling, no compression.
        void OnPreprocessTexture()
        {
            TextureImporter ti = assetImporter as TextureImporter;
            if (ti == null)
                return;
            LeanbakeManifest m = FindManifest(assetPath);
            if (m == null)
                return;
            ti.textureType = TextureImporterType.Default;
            ti.sRGBTexture = false;
            ti.textureCompression = TextureImporterCompression.Uncompressed;
            ti.mipmapEnabled = true;
            ti.filterMode = FilterMode.Trilinear;
            ti.wrapMode = WrapMode(m);
            Debug.LogWarning("leanbake: " + assetPath + ": Unity regenerates an EXR's mips; prefer the DDS");
        }
    }
}
