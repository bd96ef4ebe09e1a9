// Reads a KTX2 file with the third-party `ktx-parse` package (npm) and prints
// what it parsed as JSON, level data as base64, and whether ktx-parse's own
// serializer, laying the parsed container out again by the spec, gives back
// the very same bytes.  Usage: KTX_PARSE=DIR node ktxparse_read.mjs FILE, with
// DIR the installed package (node_modules/ktx-parse).
import { readFileSync } from "node:fs";
import { pathToFileURL } from "node:url";
import { join } from "node:path";

const mod = await import(pathToFileURL(join(process.env.KTX_PARSE, "dist", "index.mjs")).href);
const src = new Uint8Array(readFileSync(process.argv[2]));
const c = mod.read(src);
const again = mod.write(c, { keepWriter: true });
const b64 = (u8) => Buffer.from(u8.buffer, u8.byteOffset, u8.byteLength).toString("base64");
const kv = {};
for (const [k, v] of Object.entries(c.keyValue)) kv[k] = typeof v === "string" ? v : b64(v);
console.log(JSON.stringify({
  vkFormat: c.vkFormat, typeSize: c.typeSize, pixelWidth: c.pixelWidth, pixelHeight: c.pixelHeight,
  pixelDepth: c.pixelDepth, layerCount: c.layerCount, faceCount: c.faceCount, levelCount: c.levelCount,
  supercompressionScheme: c.supercompressionScheme,
  levels: c.levels.map((l) => ({ uncompressedByteLength: l.uncompressedByteLength, data: b64(l.levelData) })),
  dfd: c.dataFormatDescriptor.map((d) => ({
    vendorId: d.vendorId, descriptorType: d.descriptorType, versionNumber: d.versionNumber,
    colorModel: d.colorModel, colorPrimaries: d.colorPrimaries, transferFunction: d.transferFunction,
    flags: d.flags, texelBlockDimension: d.texelBlockDimension, bytesPlane: d.bytesPlane,
    samples: d.samples.map((s) => ({ bitOffset: s.bitOffset, bitLength: s.bitLength, channelType: s.channelType,
      samplePosition: s.samplePosition, sampleLower: s.sampleLower, sampleUpper: s.sampleUpper })),
  })),
  keyValue: kv,
  rewrittenIdentical: Buffer.compare(Buffer.from(again), Buffer.from(src)) === 0,
}));
