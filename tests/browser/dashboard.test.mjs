// Browser test of the coordinator's dashboard: the real coordinator and a real worker
// generate a small dataset while headless Chromium (Debian's /usr/bin/chromium, driven by
// playwright-core) shows it. Checks that the numbers shown equal the API's and change
// over time without a reload, that the token is asked for once, that every page renders
// (empty states where the coordinator has no data or no route yet), and, with sweep
// routes answered from a fixture of 120 cells, that the sweep pages render and update in
// place. Writes a screenshot of each page to tests/browser/artifacts/.
//
//   cargo build -p coordinator -p worker && (cd tests/browser && npm ci && node dashboard.test.mjs)
//
// Environment: CARGO_TARGET_DIR (where the binaries are; default <repo>/target),
// COORDINATOR_BIN / WORKER_BIN (explicit binaries), CHROMIUM (default /usr/bin/chromium),
// TRAJECTORIES (default 3000: one solver thread must take long enough for the page to show
// several counts on the way; since the coordinator's gRPC sockets set TCP_NODELAY, 800 QOC
// trajectories of the debug build take about 4 s, and the page showed only two counts).

import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import { mkdtempSync, mkdirSync, writeFileSync, existsSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import { randomBytes } from 'node:crypto';
import assert from 'node:assert/strict';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const ROOT = path.resolve(HERE, '../..');
const TARGET = process.env.CARGO_TARGET_DIR || path.join(ROOT, 'target');
const ARTIFACTS = path.join(HERE, 'artifacts');
const CHROMIUM = process.env.CHROMIUM || '/usr/bin/chromium';
const TRAJECTORIES = Number(process.env.TRAJECTORIES || 3000);
const started = Date.now();
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const log = (...a) => console.log(`[${((Date.now() - started) / 1000).toFixed(1).padStart(6)} s]`, ...a);

function binary(name, env) {
  const p = process.env[env] || path.join(TARGET, 'debug', name);
  if (!existsSync(p)) throw new Error(`${p} not found: build it first (cargo build -p coordinator -p worker) or set ${env}`);
  return p;
}

const children = [];
function start(bin, args, name) {
  const child = spawn(bin, args, { env: { ...process.env, NO_COLOR: '1', RUST_LOG: process.env.RUST_LOG || 'info' }, stdio: ['ignore', 'pipe', 'pipe'] });
  child.output = '';
  const keep = (d) => { child.output = (child.output + d.toString()).slice(-20000); };
  child.stdout.on('data', keep);
  child.stderr.on('data', keep);
  child.name = name;
  children.push(child);
  return child;
}

// The coordinator binds port 0 and logs the addresses it got: no race for a free port.
async function listening(child) {
  const deadline = Date.now() + 60000;
  while (Date.now() < deadline) {
    const plain = child.output.replace(/\x1b\[[0-9;]*m/g, '');
    const m = plain.match(/coordinator listening http=(\S+) grpc=(\S+)/);
    if (m) return { http: `http://${m[1]}`, grpc: `http://${m[2]}` };
    if (child.exitCode !== null) throw new Error(`coordinator exited (${child.exitCode}):\n${child.output}`);
    await sleep(50);
  }
  throw new Error(`coordinator did not start:\n${child.output}`);
}

let browser = null;
let page = null;
const pageErrors = [];

async function main() {
  rmSync(ARTIFACTS, { recursive: true, force: true });
  mkdirSync(ARTIFACTS, { recursive: true });
  const dataDir = mkdtempSync(path.join(tmpdir(), 'dashboard-test-'));
  const token = randomBytes(12).toString('hex');
  const tokenFile = path.join(dataDir, 'token');
  writeFileSync(tokenFile, token);

  const coordinator = start(binary('coordinator', 'COORDINATOR_BIN'), [
    'serve', '--data-dir', path.join(dataDir, 'data'), '--http-addr', '127.0.0.1:0', '--grpc-addr', '127.0.0.1:0',
    '--token', token, '--auth-reads',
  ], 'coordinator');
  const addr = await listening(coordinator);
  log('coordinator at', addr.http);

  const api = async (p, { method = 'GET', body, auth = true } = {}) => {
    const r = await fetch(addr.http + p, {
      method,
      headers: { ...(auth ? { Authorization: `Bearer ${token}` } : {}), ...(body ? { 'Content-Type': 'application/json' } : {}) },
      body: body ? JSON.stringify(body) : undefined,
    });
    const text = await r.text();
    return { status: r.status, json: text ? JSON.parse(text) : null, text };
  };

  // The page loads without a token; the data behind it does not.
  assert.equal((await fetch(addr.http + '/')).status, 200, 'GET / without a token');
  assert.equal((await api('/api/v1/datasets', { auth: false })).status, 401, 'reads need the token (--auth-reads)');

  const created = await api('/api/v1/datasets', { method: 'POST', body: { objective: 'qoc', trajectories: TRAJECTORIES, nodes: 30, seed: 7, shard_size: 50, job_size: 4 } });
  assert.equal(created.status, 201, created.text);
  const id = created.json.id;
  log(`dataset #${id}: ${TRAJECTORIES} QOC trajectories`);

  browser = await chromium.launch({
    executablePath: CHROMIUM,
    headless: true,
    args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  const context = await browser.newContext({ viewport: { width: 1440, height: 1000 }, acceptDownloads: true });
  page = await context.newPage();
  page.on('pageerror', (e) => pageErrors.push(e.message));
  let dialogs = 0;
  await page.exposeFunction('__tokenDialogOpened', () => { dialogs += 1; });
  await page.addInitScript(() => {
    const show = HTMLDialogElement.prototype.showModal;
    HTMLDialogElement.prototype.showModal = function () { window.__tokenDialogOpened(); return show.call(this); };
  });

  // ---- the token: asked once, kept ----
  await page.goto(`${addr.http}/#/overview`);
  await page.waitForSelector('#token-dialog[open]', { timeout: 10000 });
  await page.fill('#token-input', token);
  await page.click('#token-dialog button[value=ok]');
  await page.waitForSelector(`#datasets-table tr[data-key="${id}"] td[data-col=total]`, { timeout: 10000 });
  assert.equal(await page.textContent(`#datasets-table tr[data-key="${id}"] td[data-col=total]`), String(TRAJECTORIES));
  await page.waitForSelector('#live[data-state=live]', { timeout: 10000 });
  assert.equal(await page.evaluate(() => localStorage.getItem('quadcopter-imitation.token')), token);
  // A marker that a reload would wipe: every later number must arrive live.
  await page.evaluate(() => { window.__noReload = true; });

  // ---- a worker starts: the dataset page follows it ----
  start(binary('worker', 'WORKER_BIN'), ['--coordinator', addr.grpc, '--threads', '1', '--token-file', tokenFile, '--host', 'browser-test'], 'worker');
  await page.click('nav a[data-page=dataset]');
  await page.waitForSelector('[data-testid=ds-done]');
  const readDom = async () => page.evaluate(() => {
    const t = (k) => document.querySelector(`[data-testid=ds-${k}]`)?.textContent;
    return { done: Number(t('done')), failed: Number(t('failed')), total: Number(t('total')), state: t('state') };
  });
  const apiHistory = [];
  const seen = [];
  let midShot = false;
  const deadline = Date.now() + 180000;
  for (;;) {
    assert.ok(Date.now() < deadline, 'the dataset did not complete in 3 minutes');
    const before = (await api(`/api/v1/datasets/${id}`)).json;
    apiHistory.push({ at: Date.now(), done: before.progress.done, failed: before.progress.failed });
    const dom = await readDom();
    const after = (await api(`/api/v1/datasets/${id}`)).json;
    // Never ahead of the API, never more than a few seconds behind it.
    assert.ok(dom.done <= after.progress.done, `shown ${dom.done} converged, API ${after.progress.done}`);
    assert.ok(dom.failed <= after.progress.failed, `shown ${dom.failed} failed, API ${after.progress.failed}`);
    const old = [...apiHistory].reverse().find((h) => h.at <= Date.now() - 3500);
    if (old) assert.ok(dom.done >= old.done, `shown ${dom.done} converged, the API had ${old.done} 3.5 s ago`);
    if (seen.length) assert.ok(dom.done >= seen.at(-1).done, 'the converged count went down');
    assert.equal(dom.total, TRAJECTORIES);
    if (!seen.length || seen.at(-1).done !== dom.done) seen.push(dom);
    if (!midShot && after.progress.shards_sealed >= 1 && after.state === 'running') {
      await sleep(1500);
      await page.screenshot({ path: path.join(ARTIFACTS, 'dataset-running.png'), fullPage: true });
      midShot = true;
      log(`mid-run screenshot at ${dom.done}/${TRAJECTORIES}`);
    }
    if (after.state !== 'running' && dom.state === after.state) break;
    await sleep(500);
  }
  const finalApi = (await api(`/api/v1/datasets/${id}`)).json;
  // The last snapshot and the last poll of the page settle within a couple of seconds.
  await page.waitForFunction(([d, f]) => document.querySelector('[data-testid=ds-done]').textContent === String(d) && document.querySelector('[data-testid=ds-failed]').textContent === String(f),
    [finalApi.progress.done, finalApi.progress.failed], { timeout: 5000 });
  const finalDom = await readDom();
  assert.equal(finalDom.state, 'completed');
  assert.equal(finalDom.done, finalApi.progress.done);
  assert.equal(finalDom.failed, finalApi.progress.failed);
  assert.equal(finalDom.done + finalDom.failed, TRAJECTORIES);
  assert.ok(seen.length >= 4, `the shown count changed only ${seen.length - 1} times: ${seen.map((s) => s.done).join(', ')}`);
  assert.ok(await page.evaluate(() => window.__noReload === true), 'the page reloaded');
  log(`dataset completed: ${finalDom.done} converged, ${finalDom.failed} failed; shown counts went ${seen.map((s) => s.done).join(' → ')}`);

  // The dataset page's views after completion: histogram of every solve, samples plotted.
  const hist = (await api(`/api/v1/datasets/${id}/histogram`)).json;
  assert.equal(hist.count, TRAJECTORIES);
  const samples = (await api(`/api/v1/datasets/${id}/samples?n=8`)).json;
  assert.equal(samples.trajectories.length, Math.min(8, finalApi.progress.done));
  assert.ok(samples.trajectories.every((t) => t.t.length === 59 && t.x.length === 59 && t.u.length === 59), 'samples have 2K-1 = 59 points');
  await page.waitForFunction(() => /8 of [\d,]+ converged/.test(document.body.textContent), null, { timeout: 8000 });
  // The histogram's count is formatted as the page formats numbers (ui.js `num`: en-GB, 3,000).
  await page.waitForFunction((n) => document.body.textContent.includes(`${n} solves`), TRAJECTORIES.toLocaleString('en-GB'), { timeout: 8000 });
  await sleep(500);
  await page.screenshot({ path: path.join(ARTIFACTS, 'dataset.png'), fullPage: true });

  // ---- an action: the priority set on the page is the API's, and the overview shows it ----
  assert.equal(finalApi.priority, 0);
  await page.fill('input[aria-label=priority]', '5');
  await page.click('form:has(input[aria-label=priority]) button[type=submit]');
  const prioritised = Date.now() + 5000;
  while ((await api(`/api/v1/datasets/${id}`)).json.priority !== 5) {
    assert.ok(Date.now() < prioritised, 'the priority set on the dataset page did not reach the API');
    await sleep(200);
  }

  // ---- overview and fleet agree with the API ----
  await page.click('nav a[data-page=overview]');
  const row = `#datasets-table tr[data-key="${id}"]`;
  await page.waitForSelector(`${row} td[data-col=done]`);
  assert.equal(await page.textContent(`${row} td[data-col=done]`), String(finalApi.progress.done));
  assert.equal(await page.textContent(`${row} td[data-col=failed]`), String(finalApi.progress.failed));
  assert.equal(await page.textContent(`${row} td[data-col=state]`), 'completed');
  await page.waitForFunction((sel) => document.querySelector(sel)?.textContent === '5', `${row} td[data-col=priority]`, { timeout: 5000 });
  await page.waitForSelector('#sweeps-table .empty');
  await page.screenshot({ path: path.join(ARTIFACTS, 'overview.png'), fullPage: true });

  await page.click('nav a[data-page=fleet]');
  await page.waitForSelector('tr[data-key] td[data-col=host]');
  const workers = (await api('/api/v1/workers')).json;
  assert.equal(await page.textContent(`tr[data-key="${workers[0].id}"] td[data-col=host]`), 'browser-test');
  assert.equal(await page.textContent(`tr[data-key="${workers[0].id}"] td[data-col=threads]`), '1');
  // The fleet table formats its counts (3,000).
  assert.equal(await page.textContent(`tr[data-key="${workers[0].id}"] td[data-col=done]`), workers[0].trajectories_done.toLocaleString('en-GB'));
  await sleep(2500);
  await page.screenshot({ path: path.join(ARTIFACTS, 'fleet.png'), fullPage: true });

  // ---- pages whose routes this coordinator may not serve yet: empty states, no errors ----
  const real = await api('/api/v1/sweeps');
  if (real.status === 404) {
    for (const name of ['sweep', 'tables', 'flight']) {
      await page.click(`nav a[data-page=${name}]`);
      await page.waitForSelector('main .empty', { timeout: 5000 });
      await page.screenshot({ path: path.join(ARTIFACTS, `${name}-empty.png`), fullPage: true });
    }
    log('sweep, tables and flight pages show their empty states (no sweep API on this coordinator)');
  }
  assert.equal(dialogs, 1, `the token dialog opened ${dialogs} times`);

  // ---- sweep pages against a fixture of 120 cells ----
  await sweepFixture(context, addr, samples.trajectories[0], id);

  assert.deepEqual(pageErrors, [], 'uncaught errors in the page');
  log(`passed; screenshots in ${path.relative(ROOT, ARTIFACTS)}/`);
  rmSync(dataDir, { recursive: true, force: true });
}

// The sweep API as the lead's branch defines it, answered by page.route.
async function sweepFixture(context, addr, optimal, datasetId) {
  const units = [16, 32, 64, 128, 256, 512];
  const layers = [1, 2, 3, 4, 5];
  const acts = ['relu', 'softplus'];
  const objectives = [{ dataset_id: datasetId, objective: 'qoc' }, { dataset_id: datasetId + 1, objective: 'toc' }];
  const cells = [];
  for (const o of objectives) for (const a of acts) for (const l of layers) for (const u of units) {
    const i = cells.length;
    const mae = 0.02 + 0.3 / Math.sqrt(u * l) + (a === 'softplus' ? 0.004 : 0) + (o.objective === 'toc' ? 0.03 : 0);
    const state = i % 17 === 5 ? 'running' : i % 29 === 3 ? 'failed' : i > 100 ? 'queued' : 'done';
    cells.push({
      cell: i, ...o, units: u, layers: l, activation: a, state, trainer_id: state === 'running' ? 1 + (i % 3) : null,
      epochs: state === 'queued' ? 0 : 20 + (i % 7), best_epoch: state === 'done' ? 15 + (i % 5) : null,
      best_validation_loss: state === 'done' ? mae * mae * 3 : null,
      test: state === 'done' ? { mae_normalised: mae, mae_thrust: mae * 9, mae_pitch_rate: mae * 20, constant_mae_normalised: 0.42 } : null,
    });
  }
  const count = (s) => cells.filter((c) => c.state === s).length;
  const sweep = () => ({
    id: 1, name: 'fixture', state: 'running', created_at: Date.now() - 600000, datasets: objectives.map((o) => o.dataset_id),
    grid: { units, layers, activations: acts },
    cells: { total: cells.length, queued: count('queued'), running: count('running'), done: count('done'), failed: count('failed') },
    best: objectives.map((o) => {
      const b = cells.filter((c) => c.objective === o.objective && c.test).sort((x, y) => x.test.mae_normalised - y.test.mae_normalised)[0];
      return { ...o, activation: b.activation, cell: b.cell, units: b.units, layers: b.layers, test_mae_normalised: b.test.mae_normalised };
    }),
  });
  const history = (c) => Array.from({ length: c.epochs }, (_, e) => ({
    epoch: e + 1, train_loss: 0.2 * Math.exp(-e / 6) + 0.004, validation_loss: 0.21 * Math.exp(-e / 6) + 0.005 + (e > 16 ? 0.0004 * (e - 16) : 0),
    learning_rate: 1e-3 / 2 ** Math.floor(e / 8), seconds: 2.5, improved: e < 17,
  }));
  const lrCurve = Array.from({ length: 60 }, (_, i) => {
    const lr = 1e-6 * 10 ** (i / 10);
    const loss = 0.3 - 0.25 / (1 + Math.exp(-(Math.log10(lr) + 3.5) * 3)) + (lr > 0.05 ? (lr - 0.05) * 20 : 0);
    return { lr, loss: loss * (1 + 0.03 * Math.sin(i * 7)), smoothed: loss };
  });
  const perturbed = {
    t: optimal.t.map((t) => t * 1.06),
    x: optimal.x.map((s, i) => s.map((v, k) => v * (1 + 0.05 * Math.sin(i / 5 + k)))),
    u: optimal.u.map((u, i) => [Math.min(9.1, Math.max(0, u[0] + 0.4 * Math.sin(i / 3))), u[1] * 0.9]),
  };
  const zs = Array.from({ length: 41 }, (_, i) => -2 + i * 0.1);
  const profileRows = [];
  for (const a of acts) {
    for (const z of zs) profileRows.push([a === 'relu' ? 3 : 33, a, 'z', z, a === 'relu' ? 3.8 - Math.max(-1.5, Math.min(1.5, 2 * z)) : 3.8 - 1.5 * Math.tanh(1.3 * z), null]);
    for (const x of zs) profileRows.push([a === 'relu' ? 3 : 33, a, 'x', x, null, a === 'relu' ? Math.max(-3, Math.min(3, -4 * x)) : -3 * Math.tanh(1.4 * x)]);
  }
  const maeTable = { columns: ['units', 'layers', 'activation', 'qoc normalised', 'qoc u1', 'qoc u2', 'toc normalised', 'toc u1', 'toc u2'], rows: [] };
  for (const a of acts) for (const l of layers) for (const u of units) {
    const q = cells.find((c) => c.objective === 'qoc' && c.activation === a && c.units === u && c.layers === l);
    const t = cells.find((c) => c.objective === 'toc' && c.activation === a && c.units === u && c.layers === l);
    maeTable.rows.push([u, l, a, q.test?.mae_normalised ?? null, q.test?.mae_thrust ?? null, q.test?.mae_pitch_rate ?? null, t.test?.mae_normalised ?? null, t.test?.mae_thrust ?? null, t.test?.mae_pitch_rate ?? null]);
  }
  const aggregationCells = [0, 1, 2].map((i) => ({
    cell: i, dataset_id: datasetId + i, objective: 'qoc', units: 100, layers: 3, activation: 'relu', state: i < 2 ? 'done' : 'queued',
    epochs: i < 2 ? 40 : 0, best_epoch: i < 2 ? 35 : null, best_validation_loss: i < 2 ? 0.003 : null,
    test: i < 2 ? { mae_normalised: 0.03 - 0.01 * i, mae_thrust: 0.2, mae_pitch_rate: 0.3, constant_mae_normalised: 0.42 } : null,
  }));
  const aggregationSweep = {
    ...sweep(), id: 2, name: 'dagger', datasets: [datasetId], grid: { units: [100], layers: [3], activations: ['relu'] },
    aggregation: { rounds: 2, solves_per_round: 200, flights_per_round: 800, pick: 'failure' },
    cells: { total: 3, queued: 1, running: 0, done: 2, failed: 0 }, best: [],
  };
  const rounds = aggregationCells.map((c, i) => ({
    round: i, cell: i, dataset_id: c.dataset_id, parent_dataset_id: i ? c.dataset_id - 1 : null, solves: i ? 200 : 1000,
    converged: i ? 198 : 1000, total_solves: 1000 + 200 * i, dataset_state: 'completed', training_state: c.state,
    trained_on: c.state === 'done' ? 800 + 180 * i : null, test_mae_normalised: c.test?.mae_normalised ?? null,
    evaluation: c.state === 'done' ? { flights: 100, failed: 2 - i, optimality_mean_pct: 1.5 - i, optimality_median_pct: 0.9, success_rate: 0.97, balls: [{ radius: 1e-3, share: 0.9 + 0.05 * i }] } : null,
  }));
  let requests = 0;
  await context.route(/\/api\/v1\/(sweeps|trainers)(\/|\?|$)/, async (route) => {
    requests += 1;
    const url = new URL(route.request().url());
    const p = url.pathname;
    const json = (body) => route.fulfill({ status: 200, contentType: 'application/json', body: JSON.stringify(body) });
    let m;
    if (p === '/api/v1/trainers') return json([1, 2, 3].map((i) => ({ id: i, host: `gpu-${i}`, backend: i === 3 ? 'wgpu' : 'flex', state: 'alive', seconds_since_last_poll: i === 2 ? 7.5 : 0.4, cell: cells.find((c) => c.trainer_id === i)?.cell ?? null })));
    if (p === '/api/v1/sweeps') return json([sweep()]);
    if (p === '/api/v1/sweeps/1') return json(sweep());
    if (p === '/api/v1/sweeps/1/cells') return json(cells);
    if ((m = p.match(/^\/api\/v1\/sweeps\/1\/cells\/(\d+)$/))) {
      const c = cells[Number(m[1])];
      return json({ ...c, history: history(c), lr_finder: { suggested_lr: 1e-3, steepest_lr: 3.2e-4, curve: lrCurve }, evaluation: null });
    }
    if (p.match(/^\/api\/v1\/sweeps\/1\/cells\/\d+\/flights$/)) return json({ policy: perturbed, optimal: { t: optimal.t, x: optimal.x, u: optimal.u } });
    if (p === '/api/v1/sweeps/1/tables/mae') {
      if (url.searchParams.get('format') === 'csv') return route.fulfill({ status: 200, contentType: 'text/csv', body: [maeTable.columns, ...maeTable.rows].map((r) => r.join(',')).join('\n') });
      return json(maeTable);
    }
    if (p === '/api/v1/sweeps/1/tables/profiles') return json({ columns: ['cell', 'activation', 'variable', 'value', 'thrust', 'pitch_rate'], rows: profileRows });
    // An aggregation sweep, reached by its address only (not listed, so that the pages that
    // pick a sweep keep picking sweep 1).
    if (p === '/api/v1/sweeps/2') return json(aggregationSweep);
    if (p === '/api/v1/sweeps/2/cells') return json(aggregationCells);
    if (p === '/api/v1/sweeps/2/rounds') return json(rounds);
    if ((m = p.match(/^\/api\/v1\/sweeps\/2\/cells\/(\d+)$/))) return json({ ...aggregationCells[Number(m[1])], history: [], evaluation: null });
    return route.fulfill({ status: 404, contentType: 'application/json', body: JSON.stringify({ error: `${p} not found`, field: null }) });
  });

  // Overview lists the sweep.
  await page.click('nav a[data-page=overview]');
  await page.waitForSelector('#sweeps-table tr[data-key="1"]', { timeout: 8000 });
  assert.equal(await page.textContent('#sweeps-table tr[data-key="1"] td[data-col=done]'), `${count('done')}/${cells.length}`);
  await page.screenshot({ path: path.join(ARTIFACTS, 'overview-with-sweep.png'), fullPage: true });

  // The sweep page: one heatmap cell and one table row per grid cell.
  await page.click('nav a[data-page=sweep]');
  await page.waitForFunction((n) => document.querySelectorAll('table.heatmap td[data-key]').length === n && document.querySelectorAll('.panel table tbody tr[data-key]').length >= n, cells.length, { timeout: 10000 });
  const target = cells.find((c) => c.state === 'queued');
  const sel = `table.heatmap td[data-key="${target.dataset_id}|${target.objective}|${target.activation}|${target.units}|${target.layers}"]`;
  await page.evaluate((s) => { window.__heatTd = document.querySelector(s); }, sel);
  assert.equal(await page.textContent(sel), '·');
  // A cell finishes: the next poll updates that td in place (the same element, new text).
  Object.assign(target, { state: 'done', epochs: 30, best_epoch: 24, best_validation_loss: 0.0009, test: { mae_normalised: 0.0123, mae_thrust: 0.1, mae_pitch_rate: 0.2, constant_mae_normalised: 0.42 } });
  await page.waitForFunction((s) => document.querySelector(s).textContent === '0.0123', sel, { timeout: 8000 });
  assert.ok(await page.evaluate((s) => window.__heatTd === document.querySelector(s) && window.__heatTd.isConnected, sel), 'the heatmap was rebuilt instead of updated');
  // Time one poll's DOM work with 120 cells: fetch + update must stay well under the 3 s tick.
  const tickMs = await page.evaluate(async () => {
    const t0 = performance.now();
    const r = await fetch('/api/v1/sweeps/1/cells');
    await r.json();
    return performance.now() - t0;
  });
  log(`sweep page: ${cells.length} heatmap cells updated in place; cells fetch ${tickMs.toFixed(0)} ms`);
  const first = cells.find((c) => c.state === 'done');
  await page.click(`table.heatmap td[data-key="${first.dataset_id}|${first.objective}|${first.activation}|${first.units}|${first.layers}"]`);
  await page.waitForFunction(() => /rounded up to 0\.001/.test(document.body.textContent), null, { timeout: 8000 });
  await sleep(3500); // mini charts of running cells fill on the next poll
  await page.screenshot({ path: path.join(ARTIFACTS, 'sweep.png'), fullPage: true });

  await page.click('nav a[data-page=tables]');
  await page.waitForFunction((n) => document.querySelectorAll('main table tbody tr[data-key]').length === n, maeTable.rows.length, { timeout: 8000 });
  // Sorting by the QOC column puts the smallest MAE first.
  await page.click('main th[data-col="3"]');
  const firstQoc = await page.textContent('main table tbody tr:first-child td[data-col="3"]');
  const best = Math.min(...maeTable.rows.map((r) => r[3]).filter((v) => v !== null));
  assert.equal(Number(firstQoc), Number(best.toPrecision(4)), 'sorted ascending');
  const [download] = await Promise.all([page.waitForEvent('download'), page.click('text=Download CSV')]);
  assert.equal(download.suggestedFilename(), 'sweep-1-mae.csv');
  await page.screenshot({ path: path.join(ARTIFACTS, 'tables.png'), fullPage: true });

  await page.click('nav a[data-page=flight]');
  await page.waitForSelector('main form button[type=submit]');
  await page.click('main form button[type=submit]');
  await page.waitForFunction(() => /policy flies/.test(document.body.textContent), null, { timeout: 8000 });
  await page.waitForFunction(() => /Dashed: ReLU/.test(document.body.textContent), null, { timeout: 8000 });
  // The quadcopter's fixed target: one input per state, named from the problem, and no goal.
  assert.deepEqual(await page.$$eval('main form input[type=number]', (els) => els.map((e) => e.dataset.name)), ['x', 'vx', 'z', 'vz', 'theta']);
  assert.equal(await page.$('[data-testid=flight-goal]'), null);
  await sleep(500);
  await page.screenshot({ path: path.join(ARTIFACTS, 'flight.png'), fullPage: true });
  await goalFlight(context, page);

  await page.click('nav a[data-page=fleet]');
  await page.waitForFunction(() => document.querySelectorAll('tr.stale').length >= 1, null, { timeout: 8000 });
  await page.screenshot({ path: path.join(ARTIFACTS, 'fleet-with-trainers.png'), fullPage: true });

  // An aggregation sweep's page has its rounds table, one row per round, updated in place.
  await page.goto(`${addr.http}/#/sweep/2`);
  const roundRow = (r, col) => `section.panel tr[data-key="${r}"] td[data-col=${col}]`;
  await page.waitForSelector(roundRow(1, 'ball'), { timeout: 8000 });
  assert.equal(await page.textContent(roundRow(1, 'ball')), '95 %');
  assert.equal(await page.textContent(roundRow(1, 'dataset')), `#${datasetId + 1} (#${datasetId})`);
  assert.equal(await page.textContent(roundRow(2, 'optimality')), '–');
  Object.assign(rounds[2], { training_state: 'done', trained_on: 1160, evaluation: { flights: 100, failed: 0, optimality_mean_pct: 0.25, optimality_median_pct: 0.2, success_rate: 1, balls: [{ radius: 1e-3, share: 1 }] } });
  await page.waitForFunction((s) => document.querySelector(s).textContent === '0.25 %', roundRow(2, 'optimality'), { timeout: 8000 });
  await page.screenshot({ path: path.join(ARTIFACTS, 'sweep-aggregation.png'), fullPage: true });
  log('aggregation sweep page: rounds table updated in place');
  assert.ok(requests > 10, 'the fixture was used');
}

// A cell of a cart-pole dataset (goals sampled; the real /api/v1/problems/cartpole labels it),
// in a sweep (7) of its own beside the fixture's sweeps 1 and 2:
// the flight page asks for a goal beside the start and sends both.
async function goalFlight(context, page) {
  const goal = [1.5, 0, 3.141592653589793, 0];
  const x0 = [-0.5, 0.2, 0.3, 0];
  const ts = Array.from({ length: 21 }, (_, i) => i * 0.1);
  const along = (t) => x0.map((v, k) => v + (goal[k] - v) * (t / 2));
  const trajectory = { t: ts, x: ts.map(along), u: ts.map((t) => [Math.cos(3 * t)]) };
  let asked = null;
  await context.route(/\/api\/v1\/(sweeps\/7|datasets\/9001)(\/|\?|$)/, async (route) => {
    const url = new URL(route.request().url());
    const p = url.pathname;
    const json = (body) => route.fulfill({ status: 200, contentType: 'application/json', body: JSON.stringify(body) });
    if (p === '/api/v1/sweeps/7/cells') return json([{ cell: 0, state: 'done', dataset_id: 9001, objective: 'energy-time', units: 128, layers: 3, activation: 'softplus', test: null }]);
    if (p === '/api/v1/datasets/9001') return json({ id: 9001, problem: 'cartpole', state: 'done', spec: { problem: 'cartpole', objective: 'energy-time', trajectories: 1, nodes: 36, target: null } });
    if (p === '/api/v1/datasets/9001/samples') return json({ dataset_id: 9001, problem: 'cartpole', objective: 'energy-time', target: null, available: 1, trajectories: [{ trajectory_id: 0, cost: 1.2, final_time: 2, ...trajectory, goal }] });
    if (p === '/api/v1/sweeps/7/cells/0/flights') {
      asked = { x0: url.searchParams.get('x0'), goal: url.searchParams.get('goal') };
      return json({ problem: 'cartpole', x0, target: goal, objective: 'energy-time', policy: trajectory, policy_cost: 1.3, optimal: trajectory, optimal_cost: 1.2, optimal_status: 'converged' });
    }
    return route.fulfill({ status: 404, contentType: 'application/json', body: JSON.stringify({ error: `${p} not found`, field: null }) });
  });
  await page.evaluate(() => { location.hash = '#/flight/7/0'; });
  await page.waitForSelector('[data-testid=flight-goal]', { state: 'attached', timeout: 8000 });
  assert.deepEqual(await page.$$eval('main form input[type=number]', (els) => els.map((e) => e.dataset.name)),
    ['x', 'x_dot', 'theta', 'theta_dot', 'goal_x', 'goal_x_dot', 'goal_theta', 'goal_theta_dot']);
  await page.waitForFunction(() => /policy flies/.test(document.body.textContent), null, { timeout: 8000 });
  // The start and goal were filled from the dataset's trajectory and sent as they were shown.
  assert.deepEqual(asked.x0.split(',').map(Number), x0.map((v) => Number(v.toFixed(4))));
  assert.deepEqual(asked.goal.split(',').map(Number), goal.map((v) => Number(v.toFixed(4))));
  assert.ok(/force \(N\)/.test(await page.textContent('main')), 'the control chart is labelled from the problem');
  assert.ok(!/Dashed: ReLU/.test(await page.textContent('main')), 'no profiles about a target where goals are sampled');
  await page.screenshot({ path: path.join(ARTIFACTS, 'flight-goal.png'), fullPage: true });
  log('flight page: the cart-pole cell asks for a goal and flies start → goal');
}

const watchdog = setTimeout(() => { console.error('browser test: timed out after 6 minutes'); cleanup(); process.exit(1); }, 360000);

function cleanup() {
  for (const c of children) if (c.exitCode === null) c.kill('SIGTERM');
}

try {
  await main();
  clearTimeout(watchdog);
  await browser.close();
  cleanup();
  log('ok');
} catch (e) {
  console.error('\nbrowser test FAILED:', e && e.stack ? e.stack : e);
  if (pageErrors.length) console.error('page errors:', pageErrors);
  if (page) await page.screenshot({ path: path.join(ARTIFACTS, 'failure.png'), fullPage: true }).catch(() => {});
  for (const c of children) console.error(`--- ${c.name} output (tail) ---\n${c.output.slice(-3000)}`);
  if (browser) await browser.close().catch(() => {});
  cleanup();
  process.exit(1);
}
