// Stubs of the UnityEngine/UnityEditor members integrations/unity/LeanbakeImporter.cs uses,
// with the signatures of Unity's scripting reference, so that mcs can compile it here.
// They do nothing; they only fix the names and types the script assumes.
namespace UnityEngine
{
    public enum FilterMode { Point = 0, Bilinear = 1, Trilinear = 2 }
    public enum TextureWrapMode { Repeat = 0, Clamp = 1, Mirror = 2, MirrorOnce = 3 }

    public static class JsonUtility
    {
        public static T FromJson<T>(string json) { return default(T); }
    }

    public static class Debug
    {
        public static void Log(object message) { }
        public static void LogWarning(object message) { }
    }

    public class Object { }
}

namespace UnityEditor
{
    using UnityEngine;

    public class AssetImporter : UnityEngine.Object
    {
        public string assetPath { get { return ""; } }
    }

    public sealed class IHVImageFormatImporter : AssetImporter
    {
        public FilterMode filterMode { get; set; }
        public TextureWrapMode wrapMode { get; set; }
        public bool isReadable { get; set; }
        public bool streamingMipmaps { get; set; }
    }

    public enum TextureImporterType { Default = 0, NormalMap = 1 }
    public enum TextureImporterCompression { Uncompressed = 0, Compressed = 1, CompressedHQ = 2, CompressedLQ = 3 }

    public sealed class TextureImporter : AssetImporter
    {
        public TextureImporterType textureType { get; set; }
        public bool sRGBTexture { get; set; }
        public TextureImporterCompression textureCompression { get; set; }
        public bool mipmapEnabled { get; set; }
        public FilterMode filterMode { get; set; }
        public TextureWrapMode wrapMode { get; set; }
    }

    public class AssetPostprocessor
    {
        public string assetPath { get { return ""; } }
        public AssetImporter assetImporter { get { return null; } }
    }
}
