// Live progress from GET /api/v1/events (server-sent events). EventSource cannot send an
// Authorization header, so the stream is read with fetch and parsed here.

import { authHeaders, askToken } from './api.js';

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// Calls onSnapshot(snapshot) for every snapshot event and onStatus('live' | 'reconnecting'
// | 'offline') as the connection changes. Returns a function that stops it.
export function connect(onSnapshot, onStatus) {
  let stopped = false;
  let controller = null;
  let retry = 2000;

  async function readStream(response) {
    const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = '';
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buffer += value.replace(/\r\n/g, '\n');
      let end;
      while ((end = buffer.indexOf('\n\n')) >= 0) {
        const block = buffer.slice(0, end);
        buffer = buffer.slice(end + 2);
        let name = 'message';
        const data = [];
        for (const line of block.split('\n')) {
          if (line.startsWith(':')) continue;
          const colon = line.indexOf(':');
          const field = colon < 0 ? line : line.slice(0, colon);
          const v = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
          if (field === 'event') name = v;
          else if (field === 'data') data.push(v);
          else if (field === 'retry' && /^\d+$/.test(v)) retry = Number(v);
        }
        if (name === 'snapshot' && data.length) {
          try { onSnapshot(JSON.parse(data.join('\n'))); } catch (e) { console.error('bad snapshot', e); }
        }
      }
    }
  }

  (async () => {
    let failures = 0;
    while (!stopped) {
      controller = new AbortController();
      try {
        const r = await fetch('/api/v1/events', {
          headers: { Accept: 'text/event-stream', ...authHeaders() },
          signal: controller.signal,
          cache: 'no-store',
        });
        if (r.status === 401) {
          onStatus('offline');
          if (!(await askToken('Live updates need the token.'))) await sleep(10000);
          continue;
        }
        if (!r.ok) throw new Error(`events: ${r.status}`);
        failures = 0;
        onStatus('live');
        await readStream(r);
        // The server ends each stream after a while; reconnect at once.
        if (!stopped) onStatus('reconnecting');
        await sleep(100);
      } catch (e) {
        if (stopped) return;
        failures += 1;
        onStatus(failures > 3 ? 'offline' : 'reconnecting');
        await sleep(Math.min(retry * failures, 15000));
      }
    }
  })();

  return () => {
    stopped = true;
    if (controller) controller.abort();
  };
}
