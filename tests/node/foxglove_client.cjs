// The official Foxglove WebSocket client (@foxglove/ws-protocol, npm) for tests/test_foxglove_client.py.
// usage: node foxglove_client.cjs ws://HOST:PORT SUBPROTOCOL[,SUBPROTOCOL...]
// Reads commands from stdin, one JSON object a line:
//   {"op": "subscribe", "topic": T} | {"op": "getParameters", "names": [...], "id": I}
//   {"op": "setParameters", "parameters": [{name, value}], "id": I}
//   {"op": "subscribeParameterUpdates", "names": [...]} | {"op": "close"}
// Writes what the client reports to stdout, one JSON object a line ("ev": open, serverInfo,
// advertise, message (the data decoded as JSON), parameterValues, status, error, close).
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const readline = require("readline");

const [url, protocols] = process.argv.slice(2);
const out = (o) => process.stdout.write(JSON.stringify(o, (_, v) => (typeof v === "bigint" ? v.toString() : v)) + "\n");
const ws = new WebSocket(url, protocols.split(","));
ws.on("unexpected-response", (_req, res) => { out({ ev: "refused", status: res.statusCode }); process.exit(0); });
const client = new FoxgloveClient({ ws });
const channels = new Map(); // topic -> channel
const subs = new Map(); // subscription id -> topic
const decoder = new TextDecoder();

client.on("open", () => out({ ev: "open", protocol: ws.protocol }));
client.on("error", (e) => out({ ev: "error", message: String(e && e.message ? e.message : e) }));
client.on("close", () => { out({ ev: "close" }); process.exit(0); });
client.on("serverInfo", (info) => out({ ev: "serverInfo", capabilities: info.capabilities,
  supportedEncodings: info.supportedEncodings }));
client.on("status", (s) => out({ ev: "status", level: s.level, message: s.message }));
client.on("advertise", (chs) => {
  for (const c of chs) channels.set(c.topic, c);
  out({ ev: "advertise", channels: chs.map((c) => ({ topic: c.topic, encoding: c.encoding,
    schemaEncoding: c.schemaEncoding, schema: c.schema })) });
});
client.on("message", (m) => {
  const bytes = new Uint8Array(m.data.buffer, m.data.byteOffset, m.data.byteLength);
  out({ ev: "message", topic: subs.get(m.subscriptionId), timestamp: m.timestamp,
    data: JSON.parse(decoder.decode(bytes)) });
});
client.on("parameterValues", (p) => out({ ev: "parameterValues", id: p.id ?? null, parameters: p.parameters }));

readline.createInterface({ input: process.stdin }).on("line", (line) => {
  const c = JSON.parse(line);
  if (c.op === "subscribe") {
    const ch = channels.get(c.topic);
    if (ch === undefined) { out({ ev: "error", message: `no channel ${c.topic}` }); return; }
    subs.set(client.subscribe(ch.id), c.topic);
    out({ ev: "subscribed", topic: c.topic });
  } else if (c.op === "getParameters") client.getParameters(c.names, c.id);
  else if (c.op === "setParameters") client.setParameters(c.parameters, c.id);
  else if (c.op === "subscribeParameterUpdates") client.subscribeParameterUpdates(c.names);
  else if (c.op === "close") client.close();
});
