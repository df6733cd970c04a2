// Tables: the paper's MAE, optimality, stability and profile tables of a sweep, sortable,
// with CSV / Markdown downloads.

import { getOptional, download } from '../api.js';
import { h, panel, sig, KeyedTable, empty, clear, reportError } from '../ui.js';
import { chooseSweep } from './sweep.js';

export const KINDS = {
  mae: 'MAE (Table 5)',
  optimality: 'Optimality (Algorithm 1)',
  stability: 'Stability (Table 1)',
  profiles: 'Control profiles (Fig. 7)',
};

const cellText = (v) => (typeof v === 'number' ? sig(v, 4) : v === null || v === undefined ? '–' : typeof v === 'object' ? JSON.stringify(v) : String(v));

export async function mount(root, args, ctx) {
  if (!args[0]) return chooseSweep(root, 'Tables', '#/tables');
  const id = Number(args[0]);
  const kind = KINDS[args[1]] ? args[1] : 'mae';
  const base = `/api/v1/sweeps/${id}/tables/${kind}`;
  const tabs = h('div', { class: 'tabs' }, ...Object.entries(KINDS).map(([k, label]) => h('a', { href: `#/tables/${id}/${k}`, class: k === kind ? 'active' : null }, label)));
  const fmtButton = (fmt, ext) => h('button', { class: 'secondary small', onclick: () => download(`${base}?format=${fmt}`, `sweep-${id}-${kind}.${ext}`).catch(reportError) }, `Download ${fmt.toUpperCase()}`);
  const tableBox = h('div', { class: 'scroll', style: { maxHeight: '640px' } });
  const note = h('p', { class: 'hint' });
  root.append(
    h('div', { class: 'row' }, h('h2', {}, `Tables · sweep #${id}`), h('span', { class: 'spacer' }), h('a', { class: 'button secondary', href: `#/sweep/${id}` }, 'Sweep')),
    tabs,
    panel(KINDS[kind], h('div', { class: 'row' }, fmtButton('csv', 'csv'), fmtButton('markdown', 'md'), fmtButton('json', 'json'), h('code', { class: 'mono muted' }, `GET ${base}?format=csv`)), h('div', { style: { height: '8px' } }), tableBox, note),
  );

  let table = null;
  let columnsKey = '';
  ctx.every(5000, async () => {
    const t = await getOptional(`${base}?format=json`);
    if (t === null || !t.columns) {
      if (!table) clear(tableBox).append(empty('No table yet: it appears when cells of this sweep are trained (and evaluated), on a coordinator that serves the tables API.'));
      return;
    }
    const key = JSON.stringify(t.columns);
    if (key !== columnsKey) {
      columnsKey = key;
      table = new KeyedTable(t.columns.map((c, i) => ({
        key: String(i), label: c, num: t.rows.some((r) => typeof r[i] === 'number'),
        value: (r) => cellText(r.cells[i]), sort: (r) => r.cells[i],
      })), { key: (r) => r.key, sortable: true, emptyText: 'The table has no rows yet.' });
      clear(tableBox).append(table.el);
    }
    table.update(t.rows.map((cells, i) => ({ key: i, cells })));
    note.textContent = `${t.rows.length} rows · click a column to sort`;
  });
}
