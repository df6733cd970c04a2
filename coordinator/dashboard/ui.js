// DOM helpers. Tables update in place (keyed rows, a cell is touched only when its text
// changed), so a page with hundreds of rows refreshing every second stays cheap.

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') el.className = v;
    else if (k === 'text') el.textContent = v;
    else if (k.startsWith('on') && typeof v === 'function') el.addEventListener(k.slice(2), v);
    else if (k === 'dataset') Object.assign(el.dataset, v);
    else if (k === 'style' && typeof v === 'object') Object.assign(el.style, v);
    else el.setAttribute(k, v === true ? '' : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function clear(el) {
  while (el.firstChild) el.firstChild.remove();
  return el;
}

export const empty = (text) => h('p', { class: 'empty' }, text);

export function panel(title, ...children) {
  return h('section', { class: 'panel' }, title ? h('h3', {}, title) : null, ...children);
}

// ---- formatting ----
export function num(v, digits = 0) {
  if (v === null || v === undefined || Number.isNaN(v)) return '–';
  return Number(v).toLocaleString('en-GB', { minimumFractionDigits: digits, maximumFractionDigits: digits });
}
export function sig(v, digits = 3) {
  if (v === null || v === undefined || !Number.isFinite(v)) return '–';
  if (v !== 0 && (Math.abs(v) < 1e-3 || Math.abs(v) >= 1e5)) return v.toExponential(digits - 1);
  return Number(v.toPrecision(digits)).toString();
}
export function duration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return '–';
  s = Math.round(s);
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${s % 60} s`;
  return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
}
export function when(ms) {
  if (!ms) return '–';
  return new Date(ms).toLocaleString('en-GB', { hour12: false });
}
export const badge = (state) => h('span', { class: `badge ${state}` }, state);

// ---- progress bar: done / failed / running (leased) segments over the queued rest ----
export function progressBar() {
  const done = h('span', { class: 'done' });
  const failed = h('span', { class: 'failed' });
  const running = h('span', { class: 'running' });
  const bar = h('div', { class: 'bar' }, done, failed, running);
  bar.set = ({ total, done: d = 0, failed: f = 0, running: r = 0 }) => {
    const pct = (v) => (total > 0 ? `${(100 * v) / total}%` : '0%');
    done.style.width = pct(d);
    failed.style.width = pct(f);
    running.style.width = pct(r);
    bar.title = `${d} done · ${f} failed · ${r} running · ${Math.max(0, total - d - f - r)} queued`;
  };
  return bar;
}

export function barLegend() {
  const item = (cls, label) => h('span', {}, h('i', { style: { background: `var(--${cls})` } }), label);
  return h('div', { class: 'legend' }, item('done', 'done'), item('failed', 'failed'), item('running', 'running'), item('queued', 'queued'));
}

// ---- toasts ----
export function toast(message, kind = 'info') {
  const el = h('div', { class: `toast ${kind}` }, message);
  document.getElementById('toasts').append(el);
  setTimeout(() => el.remove(), kind === 'error' ? 8000 : 4000);
}

const reportedErrors = new Map();
// Shows an error once a minute per message: the same failure on every poll would flood the screen.
export function reportError(e) {
  console.error(e);
  const msg = e && e.message ? e.message : String(e);
  const now = Date.now();
  if ((reportedErrors.get(msg) || 0) > now - 60000) return;
  reportedErrors.set(msg, now);
  toast(msg, 'error');
}

// ---- keyed table ----
// columns: [{ key, label, value(row) -> string|number|Node, num: bool, sort(row) -> comparable }]
export class KeyedTable {
  constructor(columns, { key = (r) => r.id, onClick = null, rowClass = null, sortable = false, emptyText = 'Nothing yet.' } = {}) {
    this.columns = columns;
    this.key = key;
    this.onClick = onClick;
    this.rowClass = rowClass;
    this.rows = new Map();
    this.sort = null;
    this.emptyText = emptyText;
    this.last = [];
    const headRow = h('tr');
    for (const c of columns) {
      const th = h('th', { class: [c.num ? 'num' : '', sortable ? 'sortable' : ''].join(' ').trim() || null, 'data-col': c.key }, c.label);
      if (sortable) th.addEventListener('click', () => this.sortBy(c.key, th));
      headRow.append(th);
    }
    this.tbody = h('tbody');
    this.table = h('table', {}, h('thead', {}, headRow), this.tbody);
    this.emptyEl = empty(emptyText);
    this.el = h('div', {}, this.table, this.emptyEl);
  }

  sortBy(key, th) {
    const dir = this.sort && this.sort.key === key && this.sort.dir === 'asc' ? 'desc' : 'asc';
    this.sort = { key, dir };
    for (const other of this.table.querySelectorAll('th')) other.removeAttribute('data-dir');
    th.dataset.dir = dir;
    this.update(this.last);
  }

  update(rows) {
    this.last = rows;
    let ordered = rows;
    if (this.sort) {
      const col = this.columns.find((c) => c.key === this.sort.key);
      const f = col.sort || ((r) => {
        const v = col.value(r);
        return v instanceof Node ? v.textContent : v;
      });
      const sign = this.sort.dir === 'asc' ? 1 : -1;
      ordered = [...rows].sort((a, b) => sign * compare(f(a), f(b)));
    }
    const seen = new Set();
    let previous = null;
    for (const row of ordered) {
      const k = String(this.key(row));
      seen.add(k);
      let entry = this.rows.get(k);
      if (!entry) {
        const tr = h('tr', { 'data-key': k });
        if (this.onClick) {
          tr.classList.add('clickable');
          tr.addEventListener('click', (e) => {
            if (!e.target.closest('button, a')) this.onClick(entry.row);
          });
        }
        const cells = this.columns.map((c) => {
          const td = h('td', { 'data-col': c.key, class: c.num ? 'num' : null });
          tr.append(td);
          return { td, text: undefined };
        });
        entry = { tr, cells, row };
        this.rows.set(k, entry);
      }
      entry.row = row;
      this.columns.forEach((c, i) => setCell(entry.cells[i], c.value(row)));
      if (this.rowClass) {
        const cls = this.rowClass(row) || '';
        if (entry.cls !== cls) {
          entry.tr.className = (this.onClick ? 'clickable ' : '') + cls;
          entry.cls = cls;
        }
      }
      // Keep DOM order equal to data order, moving only rows that are out of place.
      const expected = previous ? previous.nextSibling : this.tbody.firstChild;
      if (expected !== entry.tr) this.tbody.insertBefore(entry.tr, expected);
      previous = entry.tr;
    }
    for (const [k, entry] of this.rows) {
      if (!seen.has(k)) {
        entry.tr.remove();
        this.rows.delete(k);
      }
    }
    this.emptyEl.style.display = rows.length ? 'none' : '';
    this.table.style.display = rows.length ? '' : 'none';
  }
}

function setCell(cell, v) {
  if (v instanceof Node) {
    // Nodes (buttons, bars) are built once per row and kept; a new node replaces the old.
    if (cell.node !== v) {
      clear(cell.td).append(v);
      cell.node = v;
      cell.text = undefined;
    }
    return;
  }
  const text = v === null || v === undefined ? '–' : String(v);
  if (cell.text !== text) {
    cell.td.textContent = text;
    cell.text = text;
    cell.node = null;
  }
}

export function compare(a, b) {
  const na = typeof a === 'number' ? a : parseFloat(a);
  const nb = typeof b === 'number' ? b : parseFloat(b);
  const aNum = Number.isFinite(na) && (typeof a === 'number' || /^\s*-?[\d.]/.test(a));
  const bNum = Number.isFinite(nb) && (typeof b === 'number' || /^\s*-?[\d.]/.test(b));
  if (aNum && bNum) return na - nb;
  if (aNum) return -1;
  if (bNum) return 1;
  return String(a ?? '').localeCompare(String(b ?? ''));
}

// Per-row nodes that must survive updates (a progress bar, a button) are cached by key.
export function memo(cache, key, make) {
  let v = cache.get(key);
  if (!v) {
    v = make();
    cache.set(key, v);
  }
  return v;
}

export function field(label, input) {
  return h('label', {}, label, input);
}

export function parseList(text, f = Number) {
  return String(text).split(/[\s,]+/).filter(Boolean).map(f);
}
