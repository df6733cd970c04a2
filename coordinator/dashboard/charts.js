// Charts on the vendored uPlot (window.uPlot, loaded by index.html as a classic script).
// Each chart is created once per page and fed with setData(), never rebuilt per update.

import { h } from './ui.js';

const uPlot = window.uPlot;
export const COLOURS = ['#2563eb', '#dc2626', '#16a34a', '#9333ea', '#ea580c', '#0891b2', '#db2777', '#65a30d', '#475569', '#ca8a04'];

function widthOf(el) {
  return Math.max(240, Math.floor(el.getBoundingClientRect().width || el.parentElement?.getBoundingClientRect().width || 480));
}

// Base: a uPlot that follows its container's width.
class Chart {
  constructor(container, opts, data) {
    this.container = container;
    this.el = h('div', { class: 'chart' });
    container.append(this.el);
    this.u = new uPlot({ ...opts, width: widthOf(container) }, data, this.el);
    this.observer = new ResizeObserver(() => {
      const w = widthOf(container);
      if (Math.abs(w - this.u.width) > 2) this.u.setSize({ width: w, height: this.u.height });
    });
    this.observer.observe(container);
  }
  setData(data, resetScales = true) {
    this.u.setData(data, resetScales);
  }
  redraw() {
    this.u.redraw();
  }
  destroy() {
    this.observer.disconnect();
    this.u.destroy();
    this.el.remove();
  }
}

// Tick labels of a log axis: 1e-6 … 0.01 … 100 rather than uPlot's rounded decimals.
function logTicks(u, splits) {
  return splits.map((v) => {
    if (v === null || v === undefined) return '';
    const e = Math.log10(v);
    if (Math.abs(e - Math.round(e)) > 1e-6) return '';
    return v >= 0.01 && v < 1e4 ? String(Number(v.toPrecision(2))) : `1e${Math.round(e)}`;
  });
}

// Logarithmic scales cannot show zero or negative values: they become gaps.
const positive = (arr) => arr.map((v) => (v > 0 && Number.isFinite(v) ? v : null));

// series: [{ label, stroke, dash, width, fill }]; x: { label, log, time }; y: { label, log, range }
export class LineChart extends Chart {
  constructor(container, { height = 220, series, x = {}, y = {}, draw = null, legend = true, title = null }) {
    if (title) container.append(h('div', { class: 'chart-title' }, title));
    const opts = {
      height,
      legend: { show: legend },
      scales: {
        x: { time: !!x.time, distr: x.log ? 3 : 1 },
        y: { distr: y.log ? 3 : 1, ...(y.range ? { range: y.range } : {}) },
      },
      axes: [
        { label: x.label, labelSize: 18, size: x.time ? 50 : 36, ...(x.log ? { values: logTicks } : {}) },
        { label: y.label, labelSize: 18, size: 60, ...(y.log ? { values: logTicks } : {}) },
      ],
      series: [
        { label: x.label || 'x' },
        ...series.map((s, i) => ({
          label: s.label,
          stroke: s.stroke || COLOURS[i % COLOURS.length],
          width: s.width || 1.5,
          dash: s.dash,
          fill: s.fill,
          points: { show: s.points || false, size: 4 },
          spanGaps: true,
          paths: s.paths,
        })),
      ],
      hooks: draw ? { draw: [draw] } : {},
    };
    const empty = [[], ...series.map(() => [])];
    super(container, opts, empty);
    this.logY = !!y.log;
    this.logX = !!x.log;
  }
  setData(data, resetScales = true) {
    const fixed = data.map((col, i) => (i === 0 ? (this.logX ? col.map((v) => (v > 0 ? v : null)) : col) : this.logY ? positive(col) : col));
    super.setData(fixed, resetScales);
  }
}

// Stacked histogram: bars of `a` with `b` on top (e.g. converged, failed).
export class HistogramChart extends Chart {
  constructor(container, { height = 220, labels = ['a', 'b'], colours = ['#16a34a', '#dc2626'], x = {}, y = {} }) {
    const bars = uPlot.paths.bars({ size: [0.92, 80], align: 0 });
    const opts = {
      height,
      scales: { x: { time: false }, y: { range: (u, min, max) => [0, Math.max(1, max * 1.08)] } },
      axes: [{ label: x.label, labelSize: 18, size: 36 }, { label: y.label, labelSize: 18, size: 50 }],
      series: [
        { label: x.label || 'x' },
        // Drawn first and taller: the sum, so its visible top is the second part.
        { label: `${labels[0]} + ${labels[1]}`, stroke: colours[1], fill: colours[1] + 'cc', paths: bars, points: { show: false } },
        { label: labels[0], stroke: colours[0], fill: colours[0] + 'cc', paths: bars, points: { show: false } },
      ],
    };
    super(container, opts, [[], [], []]);
  }
  // xs: bin left edges; a, b: counts per bin.
  setBins(xs, a, b) {
    this.setData([xs, a.map((v, i) => v + b[i]), a]);
  }
}

// x–z paths of the quadcopter with its attitude drawn every few points (the paper's
// Fig. 2a), or any two states of a problem (the axes named by xLabel, yLabel; theta null for
// no attitude). paths: [{ label, colour, x: [], z: [], theta: [], dash }]; target: [x, z].
export class PathChart extends Chart {
  constructor(container, { height = 320, marks = 8, xLabel = 'x (m)', yLabel = 'z (m)' } = {}) {
    const self = { paths: [], target: null, marks };
    const opts = {
      height,
      legend: { show: false },
      cursor: { show: false },
      scales: { x: { time: false }, y: {} },
      axes: [{ label: xLabel, labelSize: 18, size: 36 }, { label: yLabel, labelSize: 18, size: 50 }],
      series: [{}, { stroke: 'transparent', points: { show: false } }],
      hooks: { draw: [(u) => drawPaths(u, self)] },
    };
    super(container, opts, [[0, 1], [0, 1]]);
    this.state = self;
    this.legendEl = h('div', { class: 'legend' });
    container.append(this.legendEl);
  }
  setPaths(paths, target = null) {
    this.state.paths = paths;
    this.state.target = target;
    let [x0, x1, z0, z1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const p of paths) {
      for (const v of p.x) { x0 = Math.min(x0, v); x1 = Math.max(x1, v); }
      for (const v of p.z) { z0 = Math.min(z0, v); z1 = Math.max(z1, v); }
    }
    if (target) {
      x0 = Math.min(x0, target[0]); x1 = Math.max(x1, target[0]);
      z0 = Math.min(z0, target[1]); z1 = Math.max(z1, target[1]);
    }
    if (!Number.isFinite(x0)) [x0, x1, z0, z1] = [-1, 1, -1, 1];
    const px = Math.max(0.5, (x1 - x0) * 0.08), pz = Math.max(0.5, (z1 - z0) * 0.1);
    this.setData([[x0 - px, x1 + px], [z0 - pz, z1 + pz]]);
    this.legendEl.replaceChildren(...paths.filter((p) => p.label).map((p) => h('span', {}, h('i', { style: { background: p.colour } }), p.label)));
  }
}

function drawPaths(u, { paths, target, marks }) {
  const ctx = u.ctx;
  const X = (v) => u.valToPos(v, 'x', true);
  const Z = (v) => u.valToPos(v, 'y', true);
  const dpr = window.devicePixelRatio || 1;
  ctx.save();
  ctx.beginPath();
  ctx.rect(u.bbox.left, u.bbox.top, u.bbox.width, u.bbox.height);
  ctx.clip();
  for (const p of paths) {
    const n = p.x.length;
    if (!n) continue;
    ctx.strokeStyle = p.colour;
    ctx.lineWidth = 1.5 * dpr;
    ctx.setLineDash((p.dash || []).map((d) => d * dpr));
    ctx.beginPath();
    for (let i = 0; i < n; i++) {
      const [px, pz] = [X(p.x[i]), Z(p.z[i])];
      i ? ctx.lineTo(px, pz) : ctx.moveTo(px, pz);
    }
    ctx.stroke();
    ctx.setLineDash([]);
    if (!p.theta) continue;
    // The frame, perpendicular to the thrust (sin θ, cos θ), and a short thrust stick; drawn
    // in pixels so the angle reads true whatever the axes' scales.
    const L = 9 * dpr;
    const every = Math.max(1, Math.floor((n - 1) / marks));
    ctx.lineWidth = 2 * dpr;
    for (let i = 0; i < n; i += every) {
      const th = p.theta[i];
      const [cx, cz] = [X(p.x[i]), Z(p.z[i])];
      const [bx, bz] = [Math.cos(th), Math.sin(th)]; // body axis in pixels (z down)
      const [tx, tz] = [Math.sin(th), -Math.cos(th)];
      ctx.beginPath();
      ctx.moveTo(cx - L * bx, cz - L * bz);
      ctx.lineTo(cx + L * bx, cz + L * bz);
      ctx.moveTo(cx, cz);
      ctx.lineTo(cx + 0.6 * L * tx, cz + 0.6 * L * tz);
      ctx.stroke();
    }
  }
  if (target) {
    ctx.fillStyle = '#16a34a';
    ctx.beginPath();
    ctx.arc(X(target[0]), Z(target[1]), 5 * dpr, 0, 2 * Math.PI);
    ctx.fill();
  }
  ctx.restore();
}

// Vertical marker lines on a chart at x values: [{ x, colour, label }].
export function verticalMarks(marks) {
  return (u) => {
    const ctx = u.ctx;
    const dpr = window.devicePixelRatio || 1;
    ctx.save();
    let row = 0;
    for (const m of marks()) {
      if (m.x === null || m.x === undefined || !Number.isFinite(m.x)) continue;
      const px = u.valToPos(m.x, 'x', true);
      if (px < u.bbox.left || px > u.bbox.left + u.bbox.width) continue;
      ctx.strokeStyle = m.colour || '#111827';
      ctx.setLineDash([4 * dpr, 3 * dpr]);
      ctx.lineWidth = 1 * dpr;
      ctx.beginPath();
      ctx.moveTo(px, u.bbox.top);
      ctx.lineTo(px, u.bbox.top + u.bbox.height);
      ctx.stroke();
      if (m.label) {
        ctx.setLineDash([]);
        ctx.fillStyle = m.colour || '#111827';
        ctx.font = `${11 * dpr}px system-ui, sans-serif`;
        ctx.fillText(m.label, px + 4 * dpr, u.bbox.top + (12 + 13 * row++) * dpr);
      }
    }
    ctx.restore();
  };
}

// A sequential colour scale for heatmaps (low = good = dark green, high = pale yellow).
export function heatColour(t) {
  t = Math.min(1, Math.max(0, t));
  const stops = [[0, [20, 83, 45]], [0.35, [34, 139, 84]], [0.7, [163, 205, 92]], [1, [254, 240, 170]]];
  for (let i = 1; i < stops.length; i++) {
    if (t <= stops[i][0]) {
      const [a, ca] = stops[i - 1];
      const [b, cb] = stops[i];
      const f = (t - a) / (b - a);
      const c = ca.map((v, k) => Math.round(v + f * (cb[k] - v)));
      return { bg: `rgb(${c.join(',')})`, fg: t < 0.55 ? '#fff' : '#1d2330' };
    }
  }
  return { bg: 'rgb(254,240,170)', fg: '#1d2330' };
}
