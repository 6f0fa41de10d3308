#!/usr/bin/env node
// FlowPolicy gRPC client in Node.js: lists the served models, reads one model's spec and runs
// one Act stream (one episode session), printing a JSON report on stdout.
//
//   node act_client.js --server 127.0.0.1:50051 [--model NAME] [--steps 5] [--seed 0]
//                      [--token TOKEN] [--with-bad-request]
//
// Observations are deterministic pseudo-random float32 values (from --seed); each request
// carries noise_seed = seed * 1000 + step so that another client can reproduce the results.
// Arrays travel as flowpolicy.v1.Tensor: shape + DTYPE_FLOAT32 + raw little-endian bytes.
'use strict';

const path = require('path');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

const PROTO = path.resolve(__dirname, '..', '..', 'proto', 'flowpolicy', 'v1', 'policy.proto');

function parseArgs(argv) {
  const args = { server: '127.0.0.1:50051', model: '', steps: 5, seed: 0, token: '', withBadRequest: false };
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    const next = () => {
      if (i + 1 >= argv.length) throw new Error(`${a} needs a value`);
      return argv[++i];
    };
    if (a === '--server') args.server = next();
    else if (a === '--model') args.model = next();
    else if (a === '--steps') args.steps = parseInt(next(), 10);
    else if (a === '--seed') args.seed = parseInt(next(), 10);
    else if (a === '--token') args.token = next();
    else if (a === '--with-bad-request') args.withBadRequest = true;
    else throw new Error(`unknown argument ${a}`);
  }
  if (!(args.steps >= 1)) throw new Error('--steps must be >= 1');
  return args;
}

// A small deterministic generator (mulberry32) so the report can be replayed exactly.
function rng(seed) {
  let s = seed >>> 0;
  return () => {
    s = (s + 0x6d2b79f5) >>> 0;
    let t = s;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

function tensor(values, shape) {
  const data = Buffer.alloc(values.length * 4);
  values.forEach((v, i) => data.writeFloatLE(v, i * 4));
  return { shape, dtype: 'DTYPE_FLOAT32', data };
}

function decodeTensor(t) {
  const shape = t.shape.map(Number);
  const n = shape.reduce((a, b) => a * b, 1);
  if (t.dtype !== 'DTYPE_FLOAT32' || t.data.length !== 4 * n) throw new Error('malformed actions tensor');
  const flat = [];
  for (let i = 0; i < n; i++) flat.push(t.data.readFloatLE(i * 4));
  const rows = [];
  for (let r = 0; r < shape[0]; r++) rows.push(flat.slice(r * shape[1], (r + 1) * shape[1]));
  return { shape, rows };
}

function unary(client, method, request, metadata) {
  return new Promise((resolve, reject) => {
    client[method](request, metadata, { deadline: Date.now() + 10000 }, (err, resp) => (err ? reject(err) : resolve(resp)));
  });
}

// One Act stream, closed loop: send a request, wait for its response, send the next.
function actStream(client, metadata, requests) {
  return new Promise((resolve, reject) => {
    const call = client.Act(metadata);
    const responses = [];
    let i = 0;
    call.on('data', (resp) => {
      responses.push(resp);
      i += 1;
      if (i < requests.length) call.write(requests[i]);
      else call.end();
    });
    call.on('error', reject);
    call.on('end', () => resolve(responses));
    call.write(requests[0]);
  });
}

async function main() {
  const args = parseArgs(process.argv.slice(2));
  const def = protoLoader.loadSync(PROTO, { keepCase: true, longs: String, enums: String, defaults: true, oneofs: true });
  const pkg = grpc.loadPackageDefinition(def).flowpolicy.v1;
  const client = new pkg.PolicyService(args.server, grpc.credentials.createInsecure());
  const metadata = new grpc.Metadata();
  if (args.token) metadata.add('authorization', `Bearer ${args.token}`);

  const listed = await unary(client, 'ListModels', {}, metadata);
  const info = await unary(client, 'GetModelInfo', { model: args.model }, metadata);
  const next = rng(args.seed);
  const steps = [];
  const requests = [];
  for (let k = 0; k < args.steps; k++) {
    const points = Array.from({ length: info.n_points * 3 }, () => Math.fround(next() * 2 - 1));
    const agentPos = Array.from({ length: info.state_dim }, () => Math.fround(next()));
    const noiseSeed = args.seed * 1000 + k;
    const id = `node-${args.seed}-${k}`;
    steps.push({ request_id: id, points, agent_pos: agentPos, noise_seed: noiseSeed });
    requests.push({
      request_id: id, model: args.model, reset: k === 0, timeout_ms: 10000, noise_seed: String(noiseSeed),
      observation: { points: tensor(points, [info.n_points, 3]), agent_pos: tensor(agentPos, [info.state_dim]) },
    });
    if (args.withBadRequest && k === 0) {  // a malformed request: answered in-stream, the stream goes on
      requests.push({ request_id: 'node-bad', model: args.model,
        observation: { points: tensor([0, 0, 0], [1, 3]), agent_pos: tensor(agentPos, [info.state_dim]) } });
    }
  }
  const responses = await actStream(client, metadata, requests);
  client.close();
  const report = {
    models: listed.models.map((m) => m.name),
    info: { name: info.name, n_points: info.n_points, state_dim: info.state_dim, action_dim: info.action_dim,
            executed_steps: info.executed_steps, version: info.version, method: info.method },
    responses: responses.map((r) => ({
      request_id: r.request_id, code: r.status ? r.status.code : 0, message: r.status ? r.status.message : '',
      actions: r.actions && r.actions.data && r.actions.data.length ? decodeTensor(r.actions) : null,
      batch_size: r.timings ? r.timings.batch_size : 0, history_reset: r.history_reset,
    })),
    steps,
  };
  process.stdout.write(JSON.stringify(report) + '\n');
}

main().catch((err) => {
  process.stderr.write(`flowpolicy-act: error: ${err.details || err.message}\n`);
  process.exit(1);
});
