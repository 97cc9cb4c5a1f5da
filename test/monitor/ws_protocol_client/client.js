// Foxglove's own protocol client (@foxglove/ws-protocol, the one Foxglove's apps build on) against
// our bridge, so that compatibility is checked against the real client and not our reading of the spec.
// usage: node client.js URL SUBPROTOCOL TOPIC[,TOPIC...] SECONDS
// Prints one JSON line per event; exits 0 once every topic's first message arrived, 2 on timeout,
// 3 when the server refused the connection (with the HTTP status).
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, subprotocol, topicList, seconds] = process.argv.slice(2);
const wanted = new Set(topicList.split(","));
const out = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");

const ws = new WebSocket(url, [subprotocol]);
ws.on("unexpected-response", (_req, res) => {
  out({ event: "refused", status: res.statusCode });
  process.exit(3);
});
const client = new FoxgloveClient({ ws });
const topicOf = new Map(); // subscription id -> topic
const got = new Set();

client.on("open", () => out({ event: "open", protocol: ws.protocol }));
client.on("serverInfo", (m) => out({ event: "serverInfo", name: m.name, capabilities: m.capabilities }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out({ event: "advertise", topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName,
          schemaEncoding: ch.schemaEncoding ?? null });
    if (wanted.has(ch.topic) && ![...topicOf.values()].includes(ch.topic)) {
      topicOf.set(client.subscribe(ch.id), ch.topic);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = topicOf.get(subscriptionId);
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  out({ event: "message", topic, timestamp: timestamp.toString(), data: bytes.toString("base64") });
  got.add(topic);
  if ([...wanted].every((t) => got.has(t))) {
    client.close();
    process.exit(0);
  }
});
client.on("error", (e) => out({ event: "error", message: String((e && e.message) || e) }));
client.on("close", (ev) => out({ event: "close", code: ev.code }));
setTimeout(() => {
  out({ event: "timeout" });
  process.exit(2);
}, Number(seconds) * 1000);
