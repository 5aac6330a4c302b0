// Reads an MCAP file with @mcap/core's indexed reader (footer, summary, chunk indexes, CRCs),
// which shares no code with the Python writer, and prints one JSON object:
// {schemas: {topic: [schema name, schema encoding, message encoding]}, counts: {topic: n},
//  metadata: [names], locationFix: [first, last] decoded as JSON, publishOrdered: bool}
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const path = process.argv[2];
const fh = await open(path, "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    await fh.read(buf, 0, Number(size), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});
const schemas = {};
for (const ch of reader.channelsById.values()) {
  const s = reader.schemasById.get(ch.schemaId);
  schemas[ch.topic] = [s ? s.name : null, s ? s.encoding : null, ch.messageEncoding];
}
const counts = {};
const fixes = [];
const text = new TextDecoder();
let lastLog = -1n;
let ordered = true;
for await (const msg of reader.readMessages()) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  counts[topic] = (counts[topic] ?? 0) + 1;
  if (msg.logTime < lastLog) ordered = false;
  lastLog = msg.logTime;
  if (topic === "/nav/location") fixes.push(JSON.parse(text.decode(msg.data)));
}
const metadata = [];
for await (const m of reader.readMetadata()) metadata.push(m.name);
console.log(JSON.stringify({ schemas, counts, metadata, locationFix: [fixes[0], fixes.at(-1)], logOrdered: ordered }));
await fh.close();
