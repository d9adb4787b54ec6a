// Drives `hil view` with the Foxglove WebSocket protocol's reference client
// (@foxglove/ws-protocol, written by others), for tests/test_view.py.
//
//   node client.js URL SCRIPT.json
//
// SCRIPT: {"subscribe": [topic...], "collect_s": seconds, "get": [names] | null,
//          "sets": [[{name, value}...], ...], "after_set_get": [names], "linger_s": seconds,
//          "raw_topics": [topic...] (their payloads, base64, in "raw")}
// Prints one JSON object on stdout: serverInfo, the advertised channels (with their schemas
// parsed), per-topic message counts and log times in the collection window, the first message
// of each subscribed JSON topic, the parameter replies, status messages and the time
// broadcasts seen. Exits 0 when the script ran, 1 on a protocol or connection error.
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, scriptText] = [process.argv[2], process.argv[3]];
const script = JSON.parse(scriptText);
const out = {
  serverInfo: null, channels: [], counts: {}, firstMessage: {}, logTimes: {},
  parameterReplies: [], status: [], times: 0, lastTime: null, errors: [], raw: {},
};
const rawTopics = new Set(script.raw_topics || []);
const byId = new Map();
const subs = new Map();
const decoder = new TextDecoder();

function fail(why) {
  out.errors.push(String(why));
  process.stdout.write(JSON.stringify(out) + "\n");
  process.exit(1);
}

const timer = setTimeout(() => fail("timed out"), (script.timeout_s || 60) * 1000);
const ws = new WebSocket(url, [script.subprotocol || "foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });
let replyWaiter = null;

client.on("error", (e) => out.errors.push(String(e && e.message ? e.message : e)));
client.on("close", () => { if (!out.done) fail("connection closed"); });
client.on("serverInfo", (info) => { out.serverInfo = info; });
client.on("status", (s) => out.status.push(s));
client.on("time", (t) => { out.times += 1; out.lastTime = Number(t.timestamp); });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    let parsed = null;
    if (ch.schemaEncoding === "jsonschema") {
      try { parsed = JSON.parse(ch.schema); } catch (e) { out.errors.push(`schema of ${ch.topic}: ${e}`); }
    }
    byId.set(ch.id, ch);
    out.channels.push({ id: ch.id, topic: ch.topic, encoding: ch.encoding,
      schemaName: ch.schemaName, schemaEncoding: ch.schemaEncoding, schema: parsed });
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = subs.get(subscriptionId);
  if (topic === undefined || !out.collecting) return;
  out.counts[topic] = (out.counts[topic] || 0) + 1;
  (out.logTimes[topic] = out.logTimes[topic] || []).push(Number(timestamp));
  if (rawTopics.has(topic)) {
    (out.raw[topic] = out.raw[topic] || []).push(
      Buffer.from(data.buffer, data.byteOffset, data.byteLength).toString("base64"));
  }
  const ch = [...byId.values()].find((c) => c.topic === topic);
  if (ch && ch.encoding === "json" && out.firstMessage[topic] === undefined) {
    try { out.firstMessage[topic] = JSON.parse(decoder.decode(data)); } catch (e) { out.errors.push(`${topic}: ${e}`); }
  } else if (ch && out.firstMessage[topic] === undefined) {
    out.firstMessage[topic] = { bytes: data.byteLength };
  }
});
client.on("parameterValues", (ev) => {
  out.parameterReplies.push(ev);
  if (replyWaiter && ev.id === replyWaiter.id) { const w = replyWaiter; replyWaiter = null; w.resolve(ev); }
});

function request(send, id) {
  return new Promise((resolve) => { replyWaiter = { id, resolve }; send(id); });
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

async function waitFor(check, ms, what) {
  const end = Date.now() + ms;
  while (!check()) {
    if (Date.now() > end) fail(`no ${what}`);
    await sleep(20);
  }
}

client.on("open", async () => {
  try {
    await waitFor(() => out.serverInfo && out.channels.length > 0, 20000, "advertisements");
    await sleep(200); // every advertisement arrives in one message; a second one would follow at once
    for (const topic of script.subscribe || []) {
      const ch = out.channels.find((c) => c.topic === topic);
      if (!ch) fail(`no channel ${topic} advertised`);
      subs.set(client.subscribe(ch.id), topic);
    }
    if (script.param_subscribe) client.subscribeParameterUpdates(script.param_subscribe);
    if (script.collect_s) {
      await sleep(300); // the subscriptions take effect
      out.collecting = true;
      out.collectStart = Date.now();
      await sleep(script.collect_s * 1000);
      out.collectEnd = Date.now();
    }
    out.collecting = true;
    if (script.get) out.get = await request((id) => client.getParameters(script.get, id), "get-1");
    out.sets = [];
    let n = 0;
    for (const params of script.sets || []) {
      n += 1;
      out.sets.push(await request((id) => client.setParameters(params, id), `set-${n}`));
    }
    if (script.after_set_get) out.after = await request((id) => client.getParameters(script.after_set_get, id), "get-2");
    if (script.linger_s) await sleep(script.linger_s * 1000);
    out.done = true;
    clearTimeout(timer);
    process.stdout.write(JSON.stringify(out) + "\n");
    client.close();
    process.exit(0);
  } catch (e) {
    fail(e && e.stack ? e.stack : e);
  }
});
