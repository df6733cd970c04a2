// REST client: one place that adds the token, asks for it once on a 401, and turns the
// coordinator's error shape ({"error", "field"}) into exceptions.

const KEY = 'quadcopter-imitation.token';

export class ApiError extends Error {
  constructor(status, message, field) {
    super(message);
    this.status = status;
    this.field = field;
  }
}

// `standalone` prints the dashboard's URL with its token in the fragment
// (`#token=...`, never sent to a server): keep it, and take it out of the address bar.
(function tokenFromUrl() {
  const m = /^#token=([^&]+)/.exec(location.hash);
  if (!m) return;
  try { localStorage.setItem(KEY, decodeURIComponent(m[1])); } catch { /* private mode */ }
  history.replaceState(null, '', location.pathname + location.search + '#/');
})();

export function token() {
  try { return localStorage.getItem(KEY) || null; } catch { return null; }
}

export function authHeaders() {
  const t = token();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

// One dialog at a time: concurrent 401s share the same question. After a refusal the
// dashboard stops asking on its own until the Token button is used or an action needs it.
let asking = null;
let declined = false;

export function askToken(reason, { force = false } = {}) {
  if (declined && !force) return Promise.resolve(false);
  if (asking) return asking;
  const dialog = document.getElementById('token-dialog');
  const input = document.getElementById('token-input');
  document.getElementById('token-reason').textContent = reason || 'This coordinator asks for its token.';
  input.value = token() || '';
  asking = new Promise((resolve) => {
    dialog.addEventListener('close', () => {
      asking = null;
      const v = dialog.returnValue;
      if (v === 'ok' && input.value.trim()) {
        localStorage.setItem(KEY, input.value.trim());
        declined = false;
        resolve(true);
      } else {
        if (v === 'clear') localStorage.removeItem(KEY);
        declined = true;
        resolve(false);
      }
    }, { once: true });
    dialog.showModal();
    input.focus();
  });
  return asking;
}

export async function request(method, path, body, { raw = false, action = method !== 'GET' } = {}) {
  for (let attempt = 0; ; attempt++) {
    const headers = { Accept: 'application/json', ...authHeaders() };
    const init = { method, headers, cache: 'no-store' };
    if (body !== undefined) {
      headers['Content-Type'] = 'application/json';
      init.body = typeof body === 'string' ? body : JSON.stringify(body);
    }
    const r = await fetch(path, init);
    if (r.status === 401 && attempt === 0) {
      const why = token() ? 'The saved token was refused.' : 'This coordinator asks for its token.';
      if (await askToken(why, { force: action })) continue;
    }
    if (!r.ok) {
      let e = null;
      try { e = await r.json(); } catch { /* not JSON */ }
      throw new ApiError(r.status, (e && e.error) || `${r.status} ${r.statusText}`, e && e.field);
    }
    if (raw) return r;
    const text = await r.text();
    return text ? JSON.parse(text) : null;
  }
}

export const get = (path) => request('GET', path);
export const post = (path, body) => request('POST', path, body === undefined ? {} : body);

// A read whose route may not exist on this coordinator yet (sweeps, trainers, tables):
// 404 (no such route or resource) and 405 give null, so pages can show an empty state.
export async function getOptional(path) {
  try {
    return await get(path);
  } catch (e) {
    if (e instanceof ApiError && (e.status === 404 || e.status === 405 || e.status === 501)) return null;
    throw e;
  }
}

// Downloads through fetch, so a token-protected file still arrives (a plain link can't
// send the Authorization header).
export async function download(path, filename) {
  const r = await request('GET', path, undefined, { raw: true });
  const blob = await r.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url;
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 5000);
}
