// The shearflow dashboard: plain JavaScript and SVG, served by the server itself (no build
// step, no network beyond the server). Pages are hash routes: `#/` the runs list,
// `#/runs/ID` one run, `#/sweeps` the sweeps list, `#/sweeps/ID` one sweep. Every request carries the token kept in sessionStorage, if any; the
// event stream is read with fetch (EventSource cannot send an Authorization header).
'use strict';

const TOKEN_KEY = 'shearflow.token';
// Pages of 100 runs fetched for the list, at most.
const LIST_PAGES = 10;
const LIST_REFRESH_MS = 3000;
const RUN_REFRESH_MS = 5000;
const SWEEP_REFRESH_MS = 3000;
const TERMINAL = new Set(['succeeded', 'failed', 'cancelled']);
const SVGNS = 'http://www.w3.org/2000/svg';

// ---- DOM helpers -------------------------------------------------------------------------

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  setAttrs(node, attrs);
  for (const child of children) {
    if (child !== null && child !== undefined) {
      node.append(child instanceof Node ? child : String(child));
    }
  }
  return node;
}

function svg(tag, attrs) {
  const node = document.createElementNS(SVGNS, tag);
  setAttrs(node, attrs);
  return node;
}

function setAttrs(node, attrs) {
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === false || value === null || value === undefined) continue;
    node.setAttribute(key, value === true ? '' : String(value));
  }
}

// ---- formatting --------------------------------------------------------------------------

function fmtNum(x, digits = 4) {
  if (x === null || x === undefined || !Number.isFinite(x)) return '–';
  return Number(x.toPrecision(digits)).toString();
}

function fmtDuration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return '–';
  s = Math.round(s);
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m} min ${String(s % 60).padStart(2, '0')} s`;
  const h = Math.floor(m / 60);
  if (h < 48) return `${h} h ${String(m % 60).padStart(2, '0')} min`;
  return `${Math.floor(h / 24)} d ${h % 24} h`;
}

// One formatter for every time shown (Date.toLocaleString builds one per call).
const TIME_FORMAT = new Intl.DateTimeFormat(undefined, { dateStyle: 'short', timeStyle: 'medium' });

function fmtTime(rfc3339) {
  if (!rfc3339) return '–';
  const d = new Date(rfc3339);
  return Number.isNaN(d.getTime()) ? rfc3339 : TIME_FORMAT.format(d);
}

// The fraction of simulated time done, or null.
function fraction(run) {
  if (run.state === 'succeeded') return 1;
  if (!run.progress || !run.t_end) return null;
  return Math.min(1, Math.max(0, run.progress.t / run.t_end));
}

// "0.24 %", "12 %": two significant figures below 10 %.
function percent(f) {
  const p = 100 * f;
  return `${p < 10 && p > 0 ? Number(p.toPrecision(2)) : p.toFixed(0)} %`;
}

// The outcome's reason and its details (RunOutcome is tagged by `reason`).
function outcomeText(outcome) {
  const { reason, ...rest } = outcome;
  const details = Object.entries(rest).map(([k, v]) =>
    `${k} ${Array.isArray(v) ? (v.every((x) => typeof x !== 'object') ? v.join(', ') : JSON.stringify(v)) : typeof v === 'object' ? JSON.stringify(v) : v}`);
  return details.length ? `${reason} (${details.join('; ')})` : reason;
}

function stateBadge(run) {
  const badge = el('span', { class: `state state-${run.state}`, 'data-state': run.state }, run.state);
  if (run.cancel_requested) badge.append(' (cancel requested)');
  return badge;
}

// A running run's wait for storage (RunView.storage: uploads its worker keeps and retries).
function storageText(storage) {
  const n = storage.pending_uploads;
  return `waiting for storage: ${n} upload${n === 1 ? '' : 's'} pending since ${fmtTime(storage.since)}: ${storage.last_error}`;
}

// ---- the API -----------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, problem) {
    super(describe(problem, status));
    this.status = status;
    this.problem = problem;
  }
}

// "title: detail" and one line per problem (problem+json lists every problem).
function describe(problem, status) {
  if (!problem) return `HTTP ${status}`;
  const lines = [[problem.title, problem.detail].filter(Boolean).join(': ') || `HTTP ${status}`];
  for (const p of problem.problems || []) {
    lines.push(`${p.pointer || '(request)'}: ${p.message}`);
  }
  return lines.join('\n');
}

async function problemOf(res) {
  try {
    return await res.json();
  } catch {
    return { title: res.statusText || `HTTP ${res.status}`, detail: '', problems: [] };
  }
}

function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

function headers(extra) {
  const h = Object.assign({}, extra);
  const t = token();
  if (t) h.Authorization = `Bearer ${t}`;
  return h;
}

async function api(path, { method = 'GET', signal, accept = 'application/json' } = {}) {
  const res = await fetch(path, {
    method,
    headers: headers({ Accept: accept }),
    cache: 'no-store',
    signal,
  });
  if (!res.ok) {
    const problem = await problemOf(res);
    if (res.status === 401) askForToken(problem);
    throw new ApiError(res.status, problem);
  }
  return accept === 'application/json' ? res.json() : res.text();
}

// ---- the token field ---------------------------------------------------------------------

function askForToken(problem) {
  const form = document.getElementById('token-form');
  form.hidden = false;
  document.getElementById('token-message').textContent = token()
    ? `the token was refused (${problem.detail || problem.title})`
    : 'this server needs a token';
}

function showTokenState() {
  document.getElementById('token-status').hidden = !token();
}

function setupToken() {
  const form = document.getElementById('token-form');
  form.addEventListener('submit', (e) => {
    e.preventDefault();
    const input = document.getElementById('token-input');
    const value = input.value.trim();
    if (!value) return;
    sessionStorage.setItem(TOKEN_KEY, value);
    input.value = '';
    form.hidden = true;
    showTokenState();
    route();
  });
  document.getElementById('token-forget').addEventListener('click', () => {
    sessionStorage.removeItem(TOKEN_KEY);
    showTokenState();
    route();
  });
  showTokenState();
}

// ---- pages -------------------------------------------------------------------------------

let current = null;

function route() {
  if (current) current.abort();
  current = new AbortController();
  const signal = current.signal;
  const main = document.getElementById('main');
  main.replaceChildren();
  const m = /^#\/runs\/([1-9][0-9]*)$/.exec(location.hash);
  const sw = /^#\/sweeps\/([1-9][0-9]*)$/.exec(location.hash);
  if (m) {
    runPage(main, Number(m[1]), signal);
  } else if (sw) {
    sweepPage(main, Number(sw[1]), signal);
  } else if (location.hash === '#/sweeps') {
    sweepsPage(main, signal);
  } else {
    listPage(main, signal);
  }
}

function sleep(ms, signal) {
  return new Promise((resolve) => {
    const timer = setTimeout(resolve, ms);
    signal.addEventListener('abort', () => { clearTimeout(timer); resolve(); }, { once: true });
  });
}

// ---- the runs list -----------------------------------------------------------------------

async function fetchRuns(signal) {
  const runs = [];
  let cursor = null;
  for (let page = 0; page < LIST_PAGES; page++) {
    const q = new URLSearchParams({ limit: '100' });
    if (cursor) q.set('cursor', cursor);
    const list = await api(`/v1/runs?${q}`, { signal });
    runs.push(...list.runs);
    cursor = list.next_cursor;
    if (!cursor) break;
  }
  return { runs, more: Boolean(cursor) };
}

function runRow(run) {
  const f = fraction(run);
  const progress = f === null ? '–' : el('span', {},
    el('progress', { max: '1', value: f.toFixed(4) }), ` ${percent(f)}`);
  const t = run.progress ? `${fmtNum(run.progress.t)} / ${fmtNum(run.t_end)}` : `– / ${fmtNum(run.t_end)}`;
  return el('tr', { 'data-run': run.id, 'data-state': run.state },
    el('td', { class: 'num' }, el('a', { href: `#/runs/${run.id}` }, run.id)),
    el('td', {}, run.name || ''),
    el('td', {}, stateBadge(run),
      run.storage ? el('div', { class: 'storage', 'data-storage': run.storage.pending_uploads }, storageText(run.storage)) : null),
    el('td', {}, progress),
    el('td', { class: 'num' }, t),
    el('td', { class: 'num eta' }, run.state === 'running' ? fmtDuration(run.eta_seconds) : '–'),
    el('td', {}, run.owner),
    el('td', {}, fmtTime(run.created_at)));
}

async function listPage(main, signal) {
  const note = el('p', { class: 'message', id: 'list-note' }, 'loading…');
  const error = el('p', { class: 'error', id: 'list-error' });
  const table = el('table', { class: 'runs', id: 'runs' },
    el('thead', {}, el('tr', {}, ...['id', 'name', 'state', 'progress', 't / t_end', 'ETA', 'owner', 'submitted']
      .map((h) => el('th', {}, h)))),
    el('tbody', {}));
  main.append(el('h1', {}, 'Runs'), note, error, table);
  let first = true;
  while (!signal.aborted) {
    try {
      const { runs, more } = await fetchRuns(signal);
      if (signal.aborted) return;
      const start = performance.now();
      table.tBodies[0].replaceWith(el('tbody', {}, ...runs.map(runRow)));
      // Force style and layout so that the time measured includes them.
      void table.offsetHeight;
      const end = performance.now();
      table.setAttribute('data-count', runs.length);
      if (first) {
        // Since navigation start (fetching the page, the script and the runs) and for the
        // DOM alone.
        table.setAttribute('data-ready-ms', end.toFixed(1));
        table.setAttribute('data-render-ms', (end - start).toFixed(1));
        first = false;
      }
      note.textContent = runs.length === 0 ? 'no runs yet' :
        `${runs.length} run${runs.length === 1 ? '' : 's'}${more ? ` (the newest ${runs.length})` : ''}, ` +
        `listed ${table.getAttribute('data-ready-ms')} ms after the page was opened`;
      error.textContent = '';
    } catch (e) {
      if (signal.aborted) return;
      error.textContent = e.message;
      note.textContent = '';
    }
    await sleep(LIST_REFRESH_MS, signal);
  }
}

// ---- charts ------------------------------------------------------------------------------

// A line chart in SVG against t, from 0 to the newest sample; y fixed, or fitted to the data
// (from yMin if given).
class Chart {
  constructor(id, caption, series, { yMin = null, yMax = null } = {}) {
    this.series = series; // [{key, label}]
    this.yMin = yMin;
    this.yFixed = yMin !== null && yMax !== null ? [yMin, yMax] : null;
    this.W = 640; this.H = 220;
    this.m = { l: 52, r: 24, t: 8, b: 24 };
    this.svg = svg('svg', { class: 'plot', viewBox: `0 0 ${this.W} ${this.H}`, role: 'img', 'aria-label': caption });
    this.lines = series.map((s, i) => svg('polyline', { class: `s${i}`, 'data-series': s.key, 'data-points': '0' }));
    this.axes = svg('g', {});
    this.svg.append(this.axes, ...this.lines);
    const legend = el('div', { class: 'legend' }, ...series.map((s, i) =>
      el('span', {}, el('span', { class: `swatch s${i}` }), s.label)));
    this.node = el('figure', { class: 'chart', id }, el('figcaption', {}, caption), this.svg, legend);
  }

  draw(data) {
    const { W, H, m } = this;
    const n = data.t.length;
    let [y0, y1] = this.yFixed || [Infinity, -Infinity];
    if (!this.yFixed) {
      for (const s of this.series) {
        for (const v of data[s.key]) {
          if (Number.isFinite(v)) { y0 = Math.min(y0, v); y1 = Math.max(y1, v); }
        }
      }
      if (!Number.isFinite(y0)) { y0 = 0; y1 = 1; }
      if (y1 - y0 < 1e-12 * Math.max(1, Math.abs(y1))) { y0 -= 0.5; y1 += 0.5; }
      const pad = 0.05 * (y1 - y0);
      y0 -= pad; y1 += pad;
      if (this.yMin !== null) {
        y0 = this.yMin;
        if (!(y1 > y0)) y1 = y0 + 1;
      }
    }
    const x1 = n && data.t[n - 1] > 0 ? data.t[n - 1] : 1;
    const px = (x) => m.l + (W - m.l - m.r) * (x / x1);
    const py = (y) => H - m.b - (H - m.t - m.b) * ((y - y0) / (y1 - y0));
    this.drawAxes(px, py, x1, y0, y1);
    const width = W - m.l - m.r;
    this.series.forEach((s, i) => {
      const ys = data[s.key];
      const points = decimate(data.t, ys, width * 2);
      this.lines[i].setAttribute('points', points.map(([x, y]) => `${px(x).toFixed(1)},${py(y).toFixed(1)}`).join(' '));
      this.lines[i].setAttribute('data-points', String(ys.filter(Number.isFinite).length));
    });
  }

  drawAxes(px, py, x1, y0, y1) {
    const { W, H, m } = this;
    const g = svg('g', {});
    g.append(svg('rect', { class: 'frame', x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b }));
    for (const x of ticks(0, x1)) {
      g.append(svg('line', { class: 'grid', x1: px(x), x2: px(x), y1: m.t, y2: H - m.b }));
      const label = svg('text', { x: px(x), y: H - m.b + 14, 'text-anchor': 'middle' });
      label.textContent = fmtNum(x, 3);
      g.append(label);
    }
    for (const y of ticks(y0, y1)) {
      g.append(svg('line', { class: 'grid', x1: m.l, x2: W - m.r, y1: py(y), y2: py(y) }));
      const label = svg('text', { x: m.l - 4, y: py(y) + 4, 'text-anchor': 'end' });
      label.textContent = fmtNum(y, 3);
      g.append(label);
    }
    this.axes.replaceWith(g);
    this.axes = g;
  }
}

// About 5 round ticks in [a, b].
function ticks(a, b) {
  const span = b - a;
  if (!(span > 0)) return [a];
  const raw = span / 5;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((k) => k * mag).find((s) => s >= raw);
  const out = [];
  for (let v = Math.ceil(a / step) * step; v <= b + 1e-9 * span; v += step) out.push(Math.abs(v) < 1e-12 * step ? 0 : v);
  return out;
}

// At most about `max` points: the lowest and highest of each bucket, in order, so that an
// oscillation survives.
function decimate(ts, ys, max) {
  const pts = [];
  for (let i = 0; i < ts.length; i++) if (Number.isFinite(ys[i])) pts.push([ts[i], ys[i]]);
  if (pts.length <= max) return pts;
  const size = Math.ceil(pts.length / (max / 2));
  const out = [];
  for (let i = 0; i < pts.length; i += size) {
    let lo = pts[i]; let hi = pts[i]; let loAt = i; let hiAt = i;
    for (let j = i; j < Math.min(i + size, pts.length); j++) {
      if (pts[j][1] < lo[1]) { lo = pts[j]; loAt = j; }
      if (pts[j][1] > hi[1]) { hi = pts[j]; hiAt = j; }
    }
    if (loAt === hiAt) out.push(lo); else if (loAt < hiAt) out.push(lo, hi); else out.push(hi, lo);
  }
  const last = pts[pts.length - 1];
  if (out[out.length - 1] !== last) out.push(last);
  return out;
}

// ---- the event stream --------------------------------------------------------------------

// Reads `url` as server-sent events until the stream ends (resolves true after an `end`
// event), calling onEvent(kind, data, id). `last` is the Last-Event-ID to resume after.
async function readEvents(url, last, signal, onEvent) {
  const h = headers({ Accept: 'text/event-stream' });
  if (last !== null) h['Last-Event-ID'] = String(last);
  const res = await fetch(url, { headers: h, cache: 'no-store', signal });
  if (!res.ok) {
    const problem = await problemOf(res);
    if (res.status === 401) askForToken(problem);
    throw new ApiError(res.status, problem);
  }
  const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  let ev = { kind: 'message', data: [], id: null };
  let ended = false;
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return ended;
    buffer += value;
    let nl;
    while ((nl = buffer.indexOf('\n')) >= 0) {
      let line = buffer.slice(0, nl);
      buffer = buffer.slice(nl + 1);
      if (line.endsWith('\r')) line = line.slice(0, -1);
      if (line === '') {
        if (ev.data.length) {
          if (ev.kind === 'end') ended = true;
          onEvent(ev.kind, ev.data.join('\n'), ev.id);
        }
        ev = { kind: 'message', data: [], id: null };
        continue;
      }
      if (line.startsWith(':')) continue;
      const colon = line.indexOf(':');
      const field = colon < 0 ? line : line.slice(0, colon);
      let v = colon < 0 ? '' : line.slice(colon + 1);
      if (v.startsWith(' ')) v = v.slice(1);
      if (field === 'data') ev.data.push(v);
      else if (field === 'event') ev.kind = v;
      else if (field === 'id') ev.id = v;
    }
  }
}

// ---- one run -----------------------------------------------------------------------------

function runPage(main, id, signal) {
  const title = el('h1', {}, `Run ${id}`);
  const summary = el('dl', { class: 'summary', id: 'summary' });
  const cancel = el('button', { id: 'cancel', type: 'button', disabled: true }, 'Cancel');
  const resume = el('button', { id: 'resume', type: 'button', disabled: true }, 'Resume');
  const actionMessage = el('span', { class: 'message', id: 'action-message' });
  const error = el('p', { class: 'error', id: 'run-error' });
  const streamNote = el('p', { class: 'message', id: 'stream-note' });
  const charts = el('div', { class: 'charts', id: 'charts' });
  main.append(title, summary, el('div', { class: 'actions' }, cancel, resume, actionMessage), error, charts, streamNote);

  const data = { t: [], pz: [], yp: [], px: [], py: [], mpz: [], wss: [], n1: [] };
  let view = null;
  let plots = null;
  let last = null; // the id of the last event read
  let following = false;
  let dirty = false;

  function choosePlots(sample) {
    if (sample.pz !== undefined && sample.pz !== null) {
      return [
        new Chart('chart-orientation', 'p_z against t: the axis component along the vorticity', [{ key: 'pz', label: 'p_z' }], { yMin: -1, yMax: 1 }),
        new Chart('chart-yp', '|y_p| against t: distance of the centre from the mid-plane', [{ key: 'yp', label: '|y_p|' }], { yMin: 0 }),
      ];
    }
    if (sample.mean_abs_pz !== undefined && sample.mean_abs_pz !== null) {
      return [
        new Chart('chart-orientation', 'mean |p_i| over the particles, against t', [
          { key: 'px', label: 'mean |p_x|' }, { key: 'py', label: 'mean |p_y|' }, { key: 'mpz', label: 'mean |p_z|' },
        ], { yMin: 0, yMax: 1 }),
        new Chart('chart-yp', 'mean |y_p| over the particles, against t', [{ key: 'yp', label: 'mean |y_p|' }], { yMin: 0 }),
      ];
    }
    return [
      new Chart('chart-wss', 'wall shear stress against t (no particles)', [{ key: 'wss', label: 'wall shear stress' }]),
      new Chart('chart-n1', 'N1, first normal stress difference, against t', [{ key: 'n1', label: 'N1' }]),
    ];
  }

  function addSample(s) {
    if (!plots) {
      plots = choosePlots(s);
      charts.replaceChildren(...plots.map((p) => p.node));
    }
    // A resumed attempt repeats the samples after its checkpoint: keep the newest.
    let n = data.t.length;
    while (n > 0 && data.t[n - 1] >= s.t) n--;
    if (n < data.t.length) for (const k of Object.keys(data)) data[k].length = n;
    const num = (v) => (v === undefined || v === null ? NaN : v);
    data.t.push(s.t);
    data.pz.push(num(s.pz));
    data.yp.push(num(s.mean_abs_yp));
    data.px.push(num(s.mean_abs_px));
    data.py.push(num(s.mean_abs_py));
    data.mpz.push(num(s.mean_abs_pz));
    data.wss.push(num(s.wall_shear_stress));
    data.n1.push(num(s.n1));
    if (!dirty) {
      dirty = true;
      requestAnimationFrame(draw);
    }
  }

  function draw() {
    dirty = false;
    if (signal.aborted || !plots) return;
    for (const p of plots) p.draw(data);
    charts.setAttribute('data-samples', String(data.t.length));
  }

  function showView(v) {
    view = v;
    title.textContent = `Run ${v.id}${v.name ? ` · ${v.name}` : ''}`;
    const f = fraction(v);
    const rows = [
      ['state', stateBadge(v)],
      ['outcome', v.outcome ? outcomeText(v.outcome) : '–'],
      ['progress', f === null ? '–' : `${percent(f)} (t = ${fmtNum(v.progress ? v.progress.t : v.t_end)} of ${fmtNum(v.t_end)})`],
      ['ETA', v.state === 'running' ? fmtDuration(v.eta_seconds) : '–'],
      ['attempt', v.attempt],
      ['owner', v.owner],
      ['submitted', fmtTime(v.created_at)],
      ['started', fmtTime(v.started_at)],
      ['ended', fmtTime(v.ended_at)],
      ['case', v.case_hash],
    ];
    if (v.storage) rows.push(['storage', storageText(v.storage)]);
    for (const w of v.warnings || []) rows.push(['warning', `${w.pointer}: ${w.message}`]);
    summary.replaceChildren(...rows.flatMap(([k, val]) => [el('dt', {}, k), el('dd', { 'data-field': k }, val)]));
    summary.setAttribute('data-state', v.state);
    cancel.disabled = !(v.state === 'queued' || v.state === 'running') || v.cancel_requested;
    resume.disabled = !(v.state === 'cancelled' || v.state === 'failed');
    if (plots) draw();
  }

  async function refresh() {
    try {
      showView(await api(`/v1/runs/${id}`, { signal }));
      error.textContent = '';
    } catch (e) {
      if (!signal.aborted) error.textContent = e.message;
    }
  }

  // One view request for a burst of events (the replay of a long history has many).
  let refreshing = null;
  function refreshSoon() {
    if (refreshing) return;
    refreshing = sleep(100, signal).then(refresh).finally(() => { refreshing = null; });
  }

  // Follows the event stream (the whole history first), reconnecting with Last-Event-ID.
  async function follow() {
    if (following) return;
    following = true;
    let delay = 1000;
    try {
      while (!signal.aborted) {
        try {
          streamNote.textContent = 'following the event stream';
          const ended = await readEvents(`/v1/runs/${id}/events`, last, signal, (kind, text, eventId) => {
            if (eventId !== null) last = Number(eventId);
            delay = 1000;
            let payload;
            try { payload = JSON.parse(text); } catch { return; }
            if (kind === 'progress') addSample(payload);
            else if (kind === 'state' || kind === 'end' || kind === 'cancel_requested') refreshSoon();
          });
          if (ended) {
            streamNote.textContent = 'the run has ended';
            return;
          }
        } catch (e) {
          if (signal.aborted) return;
          if (e instanceof ApiError && (e.status === 401 || e.status === 403 || e.status === 404)) {
            error.textContent = e.message;
            return;
          }
          streamNote.textContent = `event stream lost (${e.message}); reconnecting`;
        }
        await sleep(delay, signal);
        delay = Math.min(2 * delay, 30000);
      }
    } finally {
      following = false;
    }
  }

  async function act(verb) {
    actionMessage.textContent = `${verb}…`;
    try {
      const v = await api(`/v1/runs/${id}/${verb}`, { method: 'POST', signal });
      actionMessage.textContent = `${verb}: accepted`;
      showView(v);
      if (!TERMINAL.has(v.state)) follow();
    } catch (e) {
      if (!signal.aborted) actionMessage.textContent = `${verb} refused: ${e.message}`;
    }
  }
  cancel.addEventListener('click', () => act('cancel'));
  resume.addEventListener('click', () => act('resume'));

  (async () => {
    await refresh();
    follow();
    // The ETA and the state between events; a run resumed elsewhere is followed again.
    while (!signal.aborted) {
      await sleep(RUN_REFRESH_MS, signal);
      if (signal.aborted) return;
      await refresh();
      if (view && !TERMINAL.has(view.state)) follow();
    }
  })();
}

// ---- sweeps ------------------------------------------------------------------------------

const STATES = ['queued', 'running', 'succeeded', 'failed', 'cancelled'];
const DE = '/fluid/de';
const PZ = 'avg_mean_abs_pz';

// "succeeded 3 · running 1" with a data-* attribute per state (zero counts left out of the
// text).
function countsNode(counts, id) {
  const node = el('span', { class: 'counts', id });
  for (const s of STATES) node.setAttribute(`data-${s}`, String(counts[s]));
  const parts = STATES.filter((s) => counts[s] > 0);
  if (!parts.length) node.append('–');
  parts.forEach((s, i) => {
    if (i) node.append(' · ');
    node.append(el('span', { class: `state state-${s}`, 'data-count': s }, `${s} ${counts[s]}`));
  });
  return node;
}

function windowText(w) {
  if (w.t_from !== undefined && w.t_from !== null) return `t ≥ ${fmtNum(w.t_from)}`;
  const f = w.last_fraction ?? 0.5;
  return `the last ${fmtNum(100 * f, 3)} % of each member's t_end`;
}

function sweepRow(s) {
  return el('tr', { 'data-sweep': s.id },
    el('td', { class: 'num' }, el('a', { href: `#/sweeps/${s.id}` }, s.id)),
    el('td', {}, s.name || ''),
    el('td', {}, s.parameters.join(', ')),
    el('td', { class: 'num' }, s.member_count),
    el('td', {}, countsNode(s.counts)),
    el('td', {}, s.owner),
    el('td', {}, fmtTime(s.created_at)));
}

async function sweepsPage(main, signal) {
  const note = el('p', { class: 'message', id: 'sweeps-note' }, 'loading…');
  const error = el('p', { class: 'error', id: 'sweeps-error' });
  const table = el('table', { class: 'runs', id: 'sweeps' },
    el('thead', {}, el('tr', {}, ...['id', 'name', 'parameters', 'members', 'counts', 'owner', 'submitted']
      .map((h) => el('th', {}, h)))),
    el('tbody', {}));
  main.append(el('h1', {}, 'Sweeps'), note, error, table);
  while (!signal.aborted) {
    try {
      const list = await api('/v1/sweeps?limit=100', { signal });
      if (signal.aborted) return;
      table.tBodies[0].replaceWith(el('tbody', {}, ...list.sweeps.map(sweepRow)));
      table.setAttribute('data-count', list.sweeps.length);
      note.textContent = list.sweeps.length === 0 ? 'no sweeps yet' :
        `${list.sweeps.length} sweep${list.sweeps.length === 1 ? '' : 's'}${list.next_cursor ? ' (the newest 100)' : ''}`;
      error.textContent = '';
    } catch (e) {
      if (signal.aborted) return;
      error.textContent = e.message;
      note.textContent = '';
    }
    await sleep(LIST_REFRESH_MS, signal);
  }
}

// RFC 4180: rows of fields, quoted fields may hold commas, quotes ("") and newlines.
function parseCsv(text) {
  const rows = [];
  let row = [];
  let field = '';
  let quoted = false;
  for (let i = 0; i < text.length; i++) {
    const c = text[i];
    if (quoted) {
      if (c === '"') {
        if (text[i + 1] === '"') { field += '"'; i++; } else quoted = false;
      } else field += c;
    } else if (c === '"') quoted = true;
    else if (c === ',') { row.push(field); field = ''; }
    else if (c === '\n') { row.push(field); rows.push(row); row = []; field = ''; }
    else if (c !== '\r') field += c;
  }
  if (field !== '' || row.length) { row.push(field); rows.push(row); }
  const [head, ...body] = rows;
  return (body || []).map((r) => Object.fromEntries((head || []).map((h, i) => [h, r[i] ?? ''])));
}

// The regime plot: the time-averaged mean |p_z| of each succeeded member against De, one
// line per value of the other parameters. Returns the figure, or a note saying why none.
function regimePlot(view, rows) {
  const others = view.parameters.filter((p) => p !== DE);
  if (!view.parameters.includes(DE)) {
    return el('p', { class: 'message', id: 'regime-note' },
      `no regime plot: this sweep does not vary ${DE} (it varies ${view.parameters.join(', ')}); the members are in the table below`);
  }
  const done = rows.filter((r) => r.state === 'succeeded');
  if (rows.length && rows.every((r) => r[PZ] === '')) {
    return el('p', { class: 'message', id: 'regime-note' },
      'no regime plot: the members have no particle, so no mean |p_z|');
  }
  const groups = new Map();
  for (const r of done) {
    const x = Number(r[DE]);
    const y = r[PZ] === '' ? NaN : Number(r[PZ]);
    if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
    const key = others.map((p) => `${p} = ${r[p]}`).join(', ') || 'all members';
    if (!groups.has(key)) groups.set(key, []);
    groups.get(key).push([x, y]);
  }
  const lines = [...groups.entries()].map(([label, pts]) => ({ label, pts: pts.sort((a, b) => a[0] - b[0]) }));
  const W = 640; const H = 260; const m = { l: 52, r: 24, t: 8, b: 36 };
  const xs = lines.flatMap((l) => l.pts.map((p) => p[0]));
  let x0 = xs.length ? Math.min(...xs) : 0; let x1 = xs.length ? Math.max(...xs) : 1;
  if (!(x1 > x0)) { x0 -= 0.5; x1 += 0.5; }
  const pad = 0.05 * (x1 - x0);
  x0 -= pad; x1 += pad;
  // y fitted to the points (padded, within [0, 1]: close values stay apart).
  const ys = lines.flatMap((l) => l.pts.map((p) => p[1]));
  let y0 = ys.length ? Math.min(...ys) : 0; let y1 = ys.length ? Math.max(...ys) : 1;
  const ypad = Math.max(0.1 * (y1 - y0), 0.005);
  y0 = Math.max(0, y0 - ypad); y1 = Math.min(1, y1 + ypad);
  if (!(y1 > y0)) { y0 = 0; y1 = 1; }
  const px = (x) => m.l + (W - m.l - m.r) * ((x - x0) / (x1 - x0));
  const py = (y) => H - m.b - (H - m.t - m.b) * ((y - y0) / (y1 - y0));
  const caption = `terminal mean |p_z| against De: the time average of mean |p_z| over each member's window ` +
    `(${windowText(view.window)}; the ${PZ} column of summary.csv), ` +
    `one line per ${others.length ? others.join(', ') : 'sweep'}; succeeded members only (${done.length} of ${rows.length})`;
  const plot = svg('svg', { class: 'plot', viewBox: `0 0 ${W} ${H}`, role: 'img', 'aria-label': caption,
    'data-lines': String(lines.length) });
  plot.append(svg('rect', { class: 'frame', x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b }));
  for (const x of ticks(x0, x1)) {
    plot.append(svg('line', { class: 'grid', x1: px(x), x2: px(x), y1: m.t, y2: H - m.b }));
    const t = svg('text', { x: px(x), y: H - m.b + 14, 'text-anchor': 'middle' });
    t.textContent = fmtNum(x, 3);
    plot.append(t);
  }
  const xl = svg('text', { x: (m.l + W - m.r) / 2, y: H - 4, 'text-anchor': 'middle' });
  xl.textContent = 'De';
  const yl = svg('text', { x: 12, y: (m.t + H - m.b) / 2, 'text-anchor': 'middle',
    transform: `rotate(-90 12 ${(m.t + H - m.b) / 2})` });
  yl.textContent = 'mean |p_z|';
  plot.append(xl, yl);
  for (const y of ticks(y0, y1)) {
    plot.append(svg('line', { class: 'grid', x1: m.l, x2: W - m.r, y1: py(y), y2: py(y) }));
    const t = svg('text', { x: m.l - 4, y: py(y) + 4, 'text-anchor': 'end' });
    t.textContent = fmtNum(y, 3);
    plot.append(t);
  }
  lines.forEach((l, i) => {
    const cls = `s${i % 6}`;
    const g = svg('g', { class: `line ${cls}`, 'data-group': l.label, 'data-points': String(l.pts.length) });
    g.append(svg('polyline', { class: cls, points: l.pts.map(([x, y]) => `${px(x).toFixed(1)},${py(y).toFixed(1)}`).join(' ') }));
    for (const [x, y] of l.pts) {
      const c = svg('circle', { class: cls, cx: px(x).toFixed(1), cy: py(y).toFixed(1), r: 3, 'data-de': x, 'data-pz': y });
      const tip = svg('title', {});
      tip.textContent = `${l.label}: De ${fmtNum(x)}, |p_z| ${fmtNum(y)}`;
      c.append(tip);
      g.append(c);
    }
    plot.append(g);
  });
  const legend = el('div', { class: 'legend' }, ...lines.map((l, i) =>
    el('span', {}, el('span', { class: `swatch s${i % 6}` }), l.label)));
  const figure = el('figure', { class: 'chart', id: 'regime' }, el('figcaption', {}, caption), plot, legend);
  if (!lines.length) figure.append(el('p', { class: 'message' }, 'no succeeded member with a mean |p_z| yet'));
  return figure;
}

function paramText(v) {
  return typeof v === 'string' ? v : JSON.stringify(v);
}

function sweepPage(main, id, signal) {
  const title = el('h1', {}, `Sweep ${id}`);
  const summary = el('dl', { class: 'summary', id: 'sweep-summary' });
  const cancel = el('button', { id: 'sweep-cancel', type: 'button', disabled: true }, 'Cancel');
  const resume = el('button', { id: 'sweep-resume', type: 'button', disabled: true }, 'Resume');
  const retry = el('button', { id: 'sweep-retry', type: 'button', disabled: true }, 'Retry failed');
  const actionMessage = el('span', { class: 'message', id: 'sweep-action-message' });
  const error = el('p', { class: 'error', id: 'sweep-error' });
  const regime = el('div', { class: 'charts', id: 'regime-box' });
  const table = el('table', { class: 'runs', id: 'members' }, el('thead', {}), el('tbody', {}));
  main.append(title, summary, el('div', { class: 'actions' }, cancel, resume, retry, actionMessage),
    error, regime, el('h2', {}, 'Members'), table);
  let plotted = null; // the counts the regime plot was drawn for

  function showView(v) {
    title.textContent = `Sweep ${v.id}${v.name ? ` · ${v.name}` : ''}`;
    const rows = [
      ['counts', countsNode(v.counts, 'sweep-counts')],
      ['members', v.member_count],
      ['parameters', v.parameters.join(', ')],
      ['window', windowText(v.window)],
      ['owner', v.owner],
      ['submitted', fmtTime(v.created_at)],
      // Text, not a link: a link would be followed without the token.
      ['summary', el('code', {}, v.links.summary)],
    ];
    summary.replaceChildren(...rows.flatMap(([k, val]) => [el('dt', {}, k), el('dd', { 'data-field': k }, val)]));
    const c = v.counts;
    cancel.disabled = c.queued + c.running === 0;
    resume.disabled = c.cancelled === 0;
    retry.disabled = c.failed === 0;
    table.tHead.replaceChildren(el('tr', {}, ...['member', 'run', ...v.parameters, 'state'].map((h) => el('th', {}, h))));
    table.tBodies[0].replaceWith(el('tbody', {}, ...(v.members || []).map((mb) =>
      el('tr', { 'data-member': mb.index, 'data-run': mb.run_id, 'data-state': mb.state },
        el('td', { class: 'num' }, mb.index),
        el('td', { class: 'num' }, el('a', { href: `#/runs/${mb.run_id}` }, mb.run_id)),
        ...v.parameters.map((p) => el('td', { class: 'num', 'data-param': p }, p in mb.params ? paramText(mb.params[p]) : '–')),
        el('td', {}, stateBadge(mb))))));
    table.setAttribute('data-count', (v.members || []).length);
  }

  async function refresh() {
    try {
      const v = await api(`/v1/sweeps/${id}`, { signal });
      if (signal.aborted) return null;
      showView(v);
      const key = JSON.stringify(v.counts);
      if (key !== plotted) {
        const csv = await api(v.links.summary, { signal, accept: 'text/csv' });
        if (signal.aborted) return null;
        regime.replaceChildren(regimePlot(v, parseCsv(csv)));
        plotted = key;
      }
      error.textContent = '';
      return v;
    } catch (e) {
      if (!signal.aborted) error.textContent = e.message;
      return null;
    }
  }

  async function act(verb, label) {
    actionMessage.textContent = `${label}…`;
    try {
      const a = await api(`/v1/sweeps/${id}/${verb}`, { method: 'POST', signal });
      actionMessage.textContent = `${label}: accepted (${a.runs.length} run${a.runs.length === 1 ? '' : 's'})`;
      showView(a.sweep);
    } catch (e) {
      if (!signal.aborted) actionMessage.textContent = `${label} refused: ${e.message}`;
    }
  }
  cancel.addEventListener('click', () => act('cancel', 'cancel'));
  resume.addEventListener('click', () => act('resume', 'resume'));
  retry.addEventListener('click', () => act('retry-failed', 'retry failed'));

  (async () => {
    while (!signal.aborted) {
      await refresh();
      await sleep(SWEEP_REFRESH_MS, signal);
    }
  })();
}

// ---- start -------------------------------------------------------------------------------

setupToken();
window.addEventListener('hashchange', route);
route();
