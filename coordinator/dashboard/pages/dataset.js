// Dataset: live progress, progress over time, solve-time histogram, failures, and a sample
// of solved trajectories (x–z path with the attitude, controls against time: the paper's Fig. 2),
// labelled from the dataset's problem (its state and control names and units).

import { get } from '../api.js';
import { h, panel, num, sig, duration, badge, progressBar, barLegend, KeyedTable, empty, clear } from '../ui.js';
import { LineChart, HistogramChart, PathChart, COLOURS } from '../charts.js';
import { pathPlane, axisLabel } from '../problem.js';
import { compactDataset, cancelDataset, rerunFailed, priorityControl } from './overview.js';

const uPlot = window.uPlot;

async function chooseDataset(root) {
  const list = await get('/api/v1/datasets');
  if (!list.length) {
    root.append(h('h2', {}, 'Dataset'), empty('No datasets yet. Submit one from the Overview page.'));
    return;
  }
  // The newest running one, else the newest.
  const pick = [...list].reverse().find((d) => d.state === 'running') || list[list.length - 1];
  location.replace(`#/dataset/${pick.id}`);
}

export async function mount(root, args, ctx) {
  if (!args[0]) return chooseDataset(root);
  const id = Number(args[0]);
  const view = await get(`/api/v1/datasets/${id}`);
  const spec = view.spec;
  const problem = await get(`/api/v1/problems/${view.problem}`);
  const stateNames = problem.states.map((v) => v.name);
  const { ix, iz, itheta } = pathPlane(problem);

  const title = h('h2', {}, `Dataset #${id} · ${view.problem} · ${String(spec.objective).toUpperCase()} · `);
  const stateEl = h('span', { 'data-testid': 'ds-state' });
  title.append(stateEl);
  const cancelBtn = h('button', { class: 'small danger', onclick: () => cancelDataset({ id }) }, 'cancel');
  const priority = priorityControl('datasets', id);
  const rerunBtn = h('button', { class: 'small secondary', 'data-testid': 'ds-rerun', onclick: async () => { await rerunFailed('datasets', id); loadFailures(); } }, 'rerun failed jobs');
  const switcher = h('select', { onchange: (e) => (location.hash = `#/dataset/${e.target.value}`) });
  get('/api/v1/datasets').then((list) => {
    for (const d of list) switcher.append(h('option', { value: d.id, selected: d.id === id }, `#${d.id} ${d.spec.objective} ${d.state}`));
  });

  const stat = {};
  const cards = h('div', { class: 'cards' });
  for (const [k, label] of [['done', 'converged'], ['failed', 'failed'], ['running', 'running'], ['queued', 'queued'], ['total', 'total'], ['rate', 'trajectories / s'], ['eta', 'ETA'], ['shards', 'shards sealed']]) {
    stat[k] = h('div', { class: 'v', 'data-testid': `ds-${k}` }, '–');
    cards.append(h('div', { class: 'card' }, stat[k], h('div', { class: 'k' }, label)));
  }
  const bar = progressBar();
  const specLine = h('p', { class: 'muted mono' },
    `M = ${num(spec.trajectories)} · K = ${spec.nodes} (${2 * spec.nodes - 1} points) · seed ${spec.seed} · shard size ${num(spec.shard_size)} · job size ${spec.job_size} · ${spec.target ? `target ${JSON.stringify(spec.target)}` : 'a goal sampled per trajectory'}`);

  const timelineBox = h('div');
  const histBox = h('div');
  const histNote = h('p', { class: 'hint' });
  const failuresBox = h('div');
  const samplesNote = h('p', { class: 'hint' });
  const pathBox = h('div');
  const controlBoxes = problem.controls.map(() => h('div'));
  const goalNote = spec.target ? 'target in green' : 'each ends at its own goal';
  root.append(
    h('div', { class: 'row' }, title, h('span', { class: 'spacer' }), switcher, priority.el, cancelBtn),
    specLine,
    cards,
    h('div', { class: 'panel' }, bar, h('div', { style: { height: '6px' } }), barLegend()),
    h('div', { class: 'grid two' },
      panel('Progress over time', timelineBox),
      panel('Solve time', histBox, histNote)),
    panel('Sample trajectories', samplesNote, h('div', { class: 'grid two' },
      h('div', {}, h('div', { class: 'chart-title' }, `${stateNames[ix]}–${stateNames[iz]} path${itheta >= 0 ? ', attitude every few points' : ''}, ${goalNote}`), pathBox),
      h('div', {}, ...controlBoxes))),
    panel('Failures', failuresBox),
  );

  const timeline = new LineChart(timelineBox, { height: 220, series: [{ label: 'converged', stroke: '#16a34a' }, { label: 'failed', stroke: '#dc2626' }], x: { label: 'seconds since submission' }, y: { label: 'trajectories' } });
  const hist = new HistogramChart(histBox, { labels: ['converged', 'failed'], x: { label: 'solve time (ms)' }, y: { label: 'trajectories' } });
  const paths = new PathChart(pathBox, { height: 340, xLabel: axisLabel(problem.states[ix]), yLabel: axisLabel(problem.states[iz]) });
  ctx.onCleanup(() => { timeline.destroy(); hist.destroy(); paths.destroy(); });
  let controlCharts = null;
  ctx.onCleanup(() => controlCharts && controlCharts.forEach((c) => c.destroy()));

  const failureCounts = h('div', { class: 'row' });
  const failures = new KeyedTable([
    { key: 'trajectory', label: 'trajectory', num: true, value: (f) => f.trajectory_id },
    { key: 'status', label: 'status', value: (f) => f.status },
    { key: 'iterations', label: 'iterations', num: true, value: (f) => f.iterations },
    { key: 'attempts', label: 'attempts', num: true, value: (f) => f.attempts },
    { key: 'solve_ms', label: 'solve ms', num: true, value: (f) => sig(f.solve_ms, 3) },
    { key: 'x0', label: `x0 (${stateNames.join(', ')})`, value: (f) => f.x0.map((v) => v.toFixed(3)).join(', ') },
  ], { key: (f) => f.trajectory_id, sortable: true, emptyText: 'No failed trajectories.' });
  const retrying = new KeyedTable([
    { key: 'job', label: 'job', num: true, value: (j) => j.job_id },
    { key: 'state', label: 'state', value: (j) => j.state },
    { key: 'range', label: 'trajectories', value: (j) => `${j.first_trajectory}–${j.first_trajectory + j.trajectories - 1}` },
    { key: 'attempts', label: 'failed attempts', num: true, value: (j) => j.attempts },
    { key: 'error', label: 'last error', value: (j) => j.last_error || '–' },
  ], { key: (j) => j.job_id, emptyText: 'No job is waiting for a retry.' });
  failuresBox.append(failureCounts, h('div', { class: 'scroll' }, failures.el), h('h3', { style: { marginTop: '12px' } }, 'Jobs retrying after a failed attempt'), retrying.el);

  let state = view.state;
  let sealed = -1;
  const show = (d) => {
    state = d.state;
    stateEl.replaceChildren(badge(d.state));
    cancelBtn.style.display = d.state === 'running' ? '' : 'none';
    priority.set(d.priority);
    stat.done.textContent = d.done;
    stat.failed.textContent = d.failed;
    stat.running.textContent = d.leased;
    stat.queued.textContent = d.queued;
    stat.total.textContent = d.total;
    stat.rate.textContent = d.state === 'running' ? sig(d.trajectories_per_second, 3) : '–';
    stat.eta.textContent = d.state === 'running' ? duration(d.eta_seconds) : '–';
    stat.shards.textContent = `${d.shards_sealed}/${d.shards_total}`;
    bar.set({ total: d.total, done: d.done, failed: d.failed, running: d.leased });
    const option = switcher.querySelector(`option[value="${id}"]`);
    if (option) option.textContent = `#${id} ${d.objective} ${d.state}`;
    if (d.shards_sealed !== sealed) {
      sealed = d.shards_sealed;
      loadSamples().catch((e) => console.error(e));
    }
  };
  show(compactDataset(view));
  ctx.onSnapshot((s) => {
    const d = s.datasets.find((x) => x.id === id);
    if (d) show(d);
  });

  const loadTimeline = async () => {
    const t = await get(`/api/v1/datasets/${id}/timeline?buckets=80`);
    const xs = [0, ...t.points.map((p) => (p.t_ms - t.start_ms) / 1000)];
    timeline.setData([xs, [0, ...t.points.map((p) => p.done)], [0, ...t.points.map((p) => p.failed)]]);
  };
  const loadHistogram = async () => {
    const r = await get(`/api/v1/datasets/${id}/histogram?bins=40`);
    hist.setBins(r.bins.map((b) => b.lo_ms), r.bins.map((b) => b.converged), r.bins.map((b) => b.failed));
    histNote.textContent = r.count
      ? `${num(r.count)} solves · mean ${sig(r.mean_ms, 3)} ms · median ${sig(r.median_ms, 3)} ms · p90 ${sig(r.p90_ms, 3)} ms · max ${sig(r.max_ms, 3)} ms${r.overflow ? ` · ${r.overflow} slower than p99 counted in the last bin` : ''}`
      : 'No trajectory solved yet.';
  };
  const loadFailures = async () => {
    const r = await get(`/api/v1/datasets/${id}/failures?limit=200`);
    failureCounts.replaceChildren(
      h('span', { class: 'muted' }, `${num(r.total)} failed trajectories${r.total > r.items.length ? ` (first ${r.items.length} shown)` : ''}`),
      ...Object.entries(r.by_status).map(([s, n]) => h('span', {}, badge(s), ' ', num(n))),
    );
    // Only jobs that ran out of attempts are rerun; solver outcomes would come out the same.
    if (r.by_status.job_failed && state !== 'cancelled') failureCounts.append(rerunBtn);
    failures.update(r.items);
    retrying.update(r.retrying_jobs);
  };
  async function loadSamples() {
    const r = await get(`/api/v1/datasets/${id}/samples?n=8`);
    const trajs = r.trajectories;
    samplesNote.textContent = trajs.length
      ? `${trajs.length} of ${num(r.available)} converged trajectories in sealed shards (spread evenly over them).`
      : 'No sealed shard yet: samples appear when the first shard is complete.';
    const colour = (i) => COLOURS[i % COLOURS.length];
    paths.setPaths(trajs.map((t, i) => ({
      label: `#${t.trajectory_id} (J ${sig(t.cost, 3)}, T ${sig(t.final_time, 3)} s)`,
      colour: colour(i), x: t.x.map((p) => p[ix]), z: t.x.map((p) => p[iz]),
      theta: itheta >= 0 ? t.x.map((p) => p[itheta]) : null,
    })), r.target ? [r.target[ix], r.target[iz]] : null);
    if (!trajs.length) return;
    if (!controlCharts || controlCharts.n !== trajs.length) {
      if (controlCharts) controlCharts.forEach((c) => c.destroy());
      controlBoxes.forEach(clear);
      const series = trajs.map((t, i) => ({ label: `#${t.trajectory_id}`, stroke: colour(i) }));
      controlCharts = problem.controls.map((c, k) => new LineChart(controlBoxes[k], {
        title: `${c.name} (${c.unit})`, height: 160, series, x: { label: 't (s)' }, y: { label: c.unit }, legend: false,
      }));
      controlCharts.n = trajs.length;
    }
    controlCharts.forEach((chart, k) => chart.setData(uPlot.join(trajs.map((t) => [t.t, t.u.map((u) => u[k])]))));
  }

  // Views that change only while the dataset runs are refreshed every few seconds until then.
  let finalLoad = false;
  ctx.every(4000, async () => {
    if (state !== 'running') {
      if (finalLoad) return;
      finalLoad = true;
    }
    await Promise.all([loadTimeline(), loadHistogram(), loadFailures()]);
  });
}
