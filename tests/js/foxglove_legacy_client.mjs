// A live-view client of the legacy Foxglove WebSocket subprotocol (foxglove.websocket.v1), as
// Lichtblick and older Foxglove Studio releases speak it: the protocol's own reference client,
// FoxgloveClient of @foxglove/ws-protocol, over the `ws` package. It connects to a live run,
// subscribes to the topics given and counts what arrives; prints one JSON object.
//
// usage: node foxglove_legacy_client.mjs <url> <seconds> <topic>...
//
// It retries the connection for up to 30 s (the run may not have started its server yet).

import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, secondsArg, ...topics] = process.argv.slice(2);
const seconds = Number(secondsArg);

// A client on a new socket, its handlers attached before the socket opens (the server's first
// messages may come with the handshake's answer); resolves once it is open.
function connect(deadline, attach) {
  return new Promise((resolve, reject) => {
    const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
    const client = new FoxgloveClient({ ws });
    attach(client);
    ws.once("open", () => resolve({ ws, client }));
    ws.once("unexpected-response", (_req, res) =>
      reject(new Error(`HTTP ${res.statusCode} to the handshake`)),
    );
    ws.once("error", (e) => {
      if (Date.now() < deadline && e.code === "ECONNREFUSED") {
        setTimeout(() => connect(deadline, attach).then(resolve, reject), 50);
      } else {
        reject(e);
      }
    });
  });
}

async function main() {
  const result = {
    subprotocol: null,
    server: null,
    schemas: {},
    counts: {},
    first_log_time: {},
    last_log_time: {},
  };
  const attach = (client) => {
    const bySubscription = new Map();
    client.on("serverInfo", (info) => {
      result.server = info.name;
    });
    client.on("advertise", (channels) => {
      for (const c of channels) {
        if (topics.includes(c.topic) && !Object.hasOwn(result.schemas, c.topic)) {
          result.schemas[c.topic] = c.schemaName;
          result.counts[c.topic] = 0;
          bySubscription.set(client.subscribe(c.id), c.topic);
        }
      }
    });
    client.on("message", ({ subscriptionId, timestamp }) => {
      const topic = bySubscription.get(subscriptionId);
      if (topic === undefined) return;
      result.counts[topic] += 1;
      const t = Number(timestamp);
      if (!Object.hasOwn(result.first_log_time, topic)) result.first_log_time[topic] = t;
      result.last_log_time[topic] = t;
    });
  };
  const { ws, client } = await connect(Date.now() + 30_000, attach);
  result.subprotocol = ws.protocol;
  await new Promise((resolve) => setTimeout(resolve, seconds * 1000));
  client.close();
  process.stdout.write(JSON.stringify(result) + "\n");
}

main().then(
  () => process.exit(0),
  (e) => {
    process.stderr.write(`foxglove_legacy_client: ${e.message}\n`);
    process.exit(1);
  },
);
