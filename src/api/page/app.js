// overlapd's map page: a fleet's maps, their places (WebGL2 points, one draw call), a place's
// details, and localize answers. Plain JavaScript, no dependencies; it reads the REST API of the
// server that serves it and changes nothing but by a localize request.
'use strict';

const PALETTE = [
  [0.36, 0.62, 0.98], [0.98, 0.55, 0.24], [0.40, 0.85, 0.52], [0.93, 0.36, 0.47],
  [0.72, 0.52, 0.96], [0.96, 0.86, 0.35], [0.35, 0.86, 0.90], [0.95, 0.56, 0.80],
  [0.62, 0.72, 0.40], [0.80, 0.62, 0.46], [0.55, 0.60, 0.70], [0.99, 0.99, 0.99],
];
const POLL_MS = 2000;

const st = {
  maps: [], map: null, n: 0, ids: new Float64Array(0), x: new Float32Array(0), y: new Float32Array(0),
  sess: new Uint32Array(0), sessions: [], origin: [0, 0], lastId: 0,
  cx: 0, cy: 0, ppm: 1, hover: -1, selected: -1, answer: null, places: new Map(), drawnAt: 0,
  // the view the WebGL canvas was last drawn at; while a pan or zoom is in progress the canvas
  // is moved by a CSS transform from it to the current view, and drawn again when it settles
  drawn: null,
};
const $ = (id) => document.getElementById(id);
let gl, prog, posBuf, sessBuf, vao, uni = {};

function message(text) {
  const m = $('message');
  m.textContent = text;
  m.hidden = !text;
  if (text) setTimeout(() => { if (m.textContent === text) m.hidden = true; }, 8000);
}

// Every API call: a JSON error body becomes the message the API wrote.
async function api(path, opts) {
  const r = await fetch(path, opts);
  if (!r.ok) {
    let text = `${r.status} ${r.statusText}`;
    try { const e = await r.json(); if (e.error) text = `${e.error.code}: ${e.error.message}`; } catch (_) { /* not JSON */ }
    throw new Error(text);
  }
  return r;
}

// The binary place array of GET /v1/maps/{map}/points (src/engine/view.rs has the layout).
function parsePoints(buf) {
  const dv = new DataView(buf);
  const magic = String.fromCharCode(...new Uint8Array(buf, 0, 4));
  if (magic !== 'OVPT' || dv.getUint32(4, true) !== 1) throw new Error('unexpected place array from the server');
  const n = dv.getUint32(8, true), ns = dv.getUint32(12, true);
  const origin = [dv.getFloat64(16, true), dv.getFloat64(24, true)];
  let off = 32;
  const sessions = [];
  const dec = new TextDecoder();
  for (let i = 0; i < ns; i++) {
    const len = dv.getUint32(off, true);
    sessions.push(dec.decode(new Uint8Array(buf, off + 4, len)));
    off += 4 + len;
  }
  off = Math.ceil(off / 8) * 8;
  const ids = new Float64Array(buf, off, n); off += 8 * n;
  const x = new Float32Array(buf, off, n); off += 4 * n;
  const y = new Float32Array(buf, off, n); off += 4 * n;
  const sess = new Uint32Array(buf, off, n);
  return { n, sessions, origin, ids, x, y, sess };
}

function initGL() {
  gl = $('gl').getContext('webgl2', { antialias: false, preserveDrawingBuffer: true });
  if (!gl) { message('this browser has no WebGL2: the places cannot be drawn'); return false; }
  const vs = `#version 300 es
    in vec2 pos; in uint sess;
    uniform vec2 center; uniform vec2 scale; uniform float size; uniform vec3 palette[12];
    out vec3 color;
    void main() {
      gl_Position = vec4((pos - center) * scale, 0.0, 1.0);
      gl_PointSize = size;
      color = palette[sess % 12u];
    }`;
  const fs = `#version 300 es
    precision mediump float;
    in vec3 color; out vec4 frag;
    uniform float round;
    void main() {
      vec2 d = gl_PointCoord - vec2(0.5);
      if (round > 0.5 && dot(d, d) > 0.25) discard;
      frag = vec4(color, 1.0);
    }`;
  const sh = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  };
  prog = gl.createProgram();
  gl.attachShader(prog, sh(gl.VERTEX_SHADER, vs));
  gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
  for (const u of ['center', 'scale', 'size', 'palette', 'round']) uni[u] = gl.getUniformLocation(prog, u);
  vao = gl.createVertexArray();
  gl.bindVertexArray(vao);
  posBuf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, posBuf);
  const pl = gl.getAttribLocation(prog, 'pos');
  gl.enableVertexAttribArray(pl);
  gl.vertexAttribPointer(pl, 2, gl.FLOAT, false, 0, 0);
  sessBuf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, sessBuf);
  const sl = gl.getAttribLocation(prog, 'sess');
  gl.enableVertexAttribArray(sl);
  gl.vertexAttribIPointer(sl, 1, gl.UNSIGNED_INT, 0, 0);
  return true;
}

function upload() {
  const xy = new Float32Array(2 * st.n);
  for (let i = 0; i < st.n; i++) { xy[2 * i] = st.x[i]; xy[2 * i + 1] = st.y[i]; }
  gl.bindBuffer(gl.ARRAY_BUFFER, posBuf);
  gl.bufferData(gl.ARRAY_BUFFER, xy, gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER, sessBuf);
  gl.bufferData(gl.ARRAY_BUFFER, st.sess, gl.STATIC_DRAW);
}

function resize() {
  const dpr = window.devicePixelRatio || 1;
  for (const c of [$('gl'), $('overlay')]) {
    const w = Math.round(c.clientWidth * dpr), h = Math.round(c.clientHeight * dpr);
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  }
}

// Map metres (relative to the origin) to CSS pixels of the view, and back.
function toScreen(x, y) {
  const c = $('gl');
  return [c.clientWidth / 2 + (x - st.cx) * st.ppm, c.clientHeight / 2 - (y - st.cy) * st.ppm];
}
function toMap(px, py) {
  const c = $('gl');
  return [st.cx + (px - c.clientWidth / 2) / st.ppm, st.cy - (py - c.clientHeight / 2) / st.ppm];
}

function fit() {
  if (!st.n) { st.cx = 0; st.cy = 0; st.ppm = 2; return; }
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (let i = 0; i < st.n; i++) {
    const x = st.x[i], y = st.y[i];
    if (x < x0) x0 = x; if (x > x1) x1 = x; if (y < y0) y0 = y; if (y > y1) y1 = y;
  }
  const c = $('gl');
  st.cx = (x0 + x1) / 2; st.cy = (y0 + y1) / 2;
  st.ppm = 0.9 * Math.min(c.clientWidth / Math.max(x1 - x0, 10), c.clientHeight / Math.max(y1 - y0, 10));
}

let frame = 0, overlayFrame = 0, settleTimer = 0;
// Everything drawn again (the places and the overlay), on the next animation frame.
function redraw() { if (!frame) frame = requestAnimationFrame(draw); }
// The overlay alone (hover, selection, answers: a few shapes), on the next animation frame.
function redrawOverlay() {
  if (!overlayFrame) overlayFrame = requestAnimationFrame(() => { overlayFrame = 0; drawOverlay(); });
}

// A pan or zoom in progress: the drawn places move with a CSS transform (no WebGL draw, so a
// million places pan as smoothly as ten), the overlay is drawn at the current view, and the
// places are drawn again once the view has been still for a moment.
function preview() {
  const d = st.drawn;
  if (!d) { redraw(); return; }
  const k = st.ppm / d.ppm, tx = (d.cx - st.cx) * st.ppm, ty = -(d.cy - st.cy) * st.ppm;
  $('gl').style.transform = `translate(${tx}px, ${ty}px) scale(${k})`;
  redrawOverlay();
  clearTimeout(settleTimer);
  settleTimer = setTimeout(redraw, 150);
}

function draw() {
  frame = 0;
  clearTimeout(settleTimer);
  resize();
  const c = $('gl');
  gl.viewport(0, 0, c.width, c.height);
  gl.clearColor(0.08, 0.09, 0.11, 1);
  gl.clear(gl.COLOR_BUFFER_BIT);
  if (st.n) {
    gl.useProgram(prog);
    gl.bindVertexArray(vao);
    gl.uniform2f(uni.center, st.cx, st.cy);
    gl.uniform2f(uni.scale, 2 * st.ppm / c.clientWidth, 2 * st.ppm / c.clientHeight);
    // smaller square points for a crowded map (every fragment of a point is shaded, and the
    // round cut-out costs a discard per fragment)
    const css = Math.max(st.n > 200000 ? 2 : 4, Math.min(10, st.ppm * 1.5));
    gl.uniform1f(uni.size, css * (window.devicePixelRatio || 1));
    gl.uniform1f(uni.round, css >= 4 ? 1 : 0);
    gl.uniform3fv(uni.palette, PALETTE.flat());
    gl.drawArrays(gl.POINTS, 0, st.n);
  }
  // the new drawing and the reset transform reach the screen together
  c.style.transform = '';
  st.drawn = { cx: st.cx, cy: st.cy, ppm: st.ppm };
  drawOverlay();
  const s = $('status');
  s.dataset.drawn = String(st.n);
  s.textContent = st.map ? `${st.map}: ${st.n.toLocaleString('en')} places drawn` : 'no map';
  st.drawnAt = performance.now();
}

function ring(ctx, x, y, r, color, width) {
  ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI);
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.stroke();
}

function drawOverlay() {
  const o = $('overlay'), dpr = window.devicePixelRatio || 1;
  const ctx = o.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, o.clientWidth, o.clientHeight);
  if (st.hover >= 0) { const [x, y] = toScreen(st.x[st.hover], st.y[st.hover]); ring(ctx, x, y, 8, '#fff', 2); }
  if (st.selected >= 0) { const [x, y] = toScreen(st.x[st.selected], st.y[st.selected]); ring(ctx, x, y, 11, '#ffd84a', 3); }
  const a = st.answer;
  if (!a) return;
  ctx.font = 'bold 12px system-ui, sans-serif';
  ctx.textAlign = 'center'; ctx.textBaseline = 'middle';
  a.candidates.forEach((c, i) => {
    const [x, y] = toScreen(c.pose[3] - st.origin[0], c.pose[7] - st.origin[1]);
    ctx.beginPath(); ctx.arc(x, y, 10, 0, 2 * Math.PI);
    ctx.fillStyle = c.verified ? '#2e9e5bdd' : '#505866dd'; ctx.fill();
    ring(ctx, x, y, 10, c.verified ? '#7dffb0' : '#c8ccd4', 1.5);
    ctx.fillStyle = '#fff'; ctx.fillText(String(i + 1), x, y);
  });
  const e = a.estimate;
  if (e) {
    const [x, y] = toScreen(e.pose[3] - st.origin[0], e.pose[7] - st.origin[1]);
    const h = Math.atan2(e.pose[4], e.pose[0]);
    const len = 28, col = e.verified ? '#58d68d' : '#f0a04b';
    const tx = x + len * Math.cos(h), ty = y - len * Math.sin(h);
    ctx.strokeStyle = col; ctx.fillStyle = col; ctx.lineWidth = 4;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(tx, ty); ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(tx + 10 * Math.cos(h), ty - 10 * Math.sin(h));
    ctx.lineTo(tx + 8 * Math.cos(h + 2.2), ty - 8 * Math.sin(h + 2.2));
    ctx.lineTo(tx + 8 * Math.cos(h - 2.2), ty - 8 * Math.sin(h - 2.2));
    ctx.fill();
    ring(ctx, x, y, 6, col, 3);
  }
}

function legend() {
  $('legend').innerHTML = '';
  st.sessions.forEach((s, i) => {
    const dot = document.createElement('span');
    const c = PALETTE[i % PALETTE.length];
    dot.style.background = `rgb(${c.map((v) => Math.round(v * 255)).join(',')})`;
    $('legend').append(dot, document.createTextNode(s || '(no session)'));
  });
}

// The place nearest to a CSS pixel, within `r` pixels (-1: none).
function pick(px, py, r) {
  const [mx, my] = toMap(px, py);
  const lim = r / st.ppm, lim2 = lim * lim;
  let best = -1, bd = lim2;
  const x = st.x, y = st.y;
  for (let i = 0; i < st.n; i++) {
    const dx = x[i] - mx;
    if (dx > lim || dx < -lim) continue;
    const dy = y[i] - my, d = dx * dx + dy * dy;
    if (d <= bd) { bd = d; best = i; }
  }
  return best;
}

async function place(id) {
  if (!st.places.has(id)) st.places.set(id, api(`/v1/places/${id}`).then((r) => r.json()));
  return st.places.get(id);
}

function cell(tr, k, v) {
  const th = document.createElement('th'), td = document.createElement('td');
  th.textContent = k; td.textContent = v;
  tr.append(th, td);
}

function poseText(p) {
  const rows = [];
  for (let r = 0; r < 4; r++) rows.push(p.slice(4 * r, 4 * r + 4).map((v) => v.toFixed(3).padStart(9)).join(' '));
  return rows.join('\n');
}

async function openPlace(i) {
  st.selected = i; redrawOverlay();
  const id = st.ids[i];
  const body = $('panel-body');
  body.innerHTML = '';
  $('panel').hidden = false;
  try {
    const p = await place(id);
    const h = document.createElement('h2');
    h.id = 'place-title'; h.dataset.id = String(p.id);
    h.textContent = `place ${p.id}`;
    const t = document.createElement('table');
    for (const [k, v] of [['map', p.map], ['session', p.session], ['vehicle', p.vehicle || '—'], ['sequence', p.sequence],
      ['timestamp', p.timestamp_ms], ['stored', new Date(p.created_ms).toISOString()], ['x, y', `${p.pose[3].toFixed(2)}, ${p.pose[7].toFixed(2)}`]]) {
      cell(t.insertRow(), k, String(v));
    }
    const pose = document.createElement('div');
    pose.className = 'pose'; pose.textContent = poseText(p.pose);
    const images = ['range.png', 'cloud.png'].map((f) => {
      const img = document.createElement('img');
      if (f === 'range.png') img.className = 'range';
      img.alt = f === 'range.png' ? 'range image of the stored geometry' : 'stored geometry from above';
      img.src = `/v1/places/${p.id}/${f}`;
      img.onerror = () => { const n = document.createElement('p'); n.textContent = 'no stored geometry'; img.replaceWith(n); };
      return img;
    });
    body.append(h, t, pose, ...images);
  } catch (e) {
    message(e.message);
  }
}

function showAnswer(a) {
  st.answer = a; redrawOverlay();
  const body = $('panel-body');
  body.innerHTML = '';
  $('panel').hidden = false;
  const h = document.createElement('h2');
  h.id = 'answer-title';
  const e = a.estimate;
  h.textContent = e ? `estimate: place ${e.place_id}, ${e.verified ? 'verified' : 'not verified'}` : 'estimate: none (no candidate could be registered)';
  h.className = e && e.verified ? 'ok' : 'no';
  body.append(h);
  if (e) {
    const d = document.createElement('div');
    d.className = 'pose'; d.textContent = poseText(e.pose);
    body.append(d);
  }
  const t = document.createElement('table');
  t.id = 'candidates';
  const hr = t.insertRow();
  for (const k of ['#', 'place', 'distance', 'verified', 'fitness']) { const th = document.createElement('th'); th.textContent = k; hr.append(th); }
  a.candidates.forEach((c, i) => {
    const r = t.insertRow();
    r.dataset.place = String(c.place_id);
    const reg = c.registration;
    for (const v of [i + 1, c.place_id, c.distance.toFixed(3), c.verified ? 'yes' : 'no', reg ? reg.fitness.toFixed(3) : '—']) {
      r.insertCell().textContent = String(v);
    }
    r.title = c.reason || 'verified';
    r.className = c.verified ? 'ok' : '';
  });
  body.append(t);
}

async function localize(file) {
  if (!st.map) { message('choose a map first'); return; }
  $('status').textContent = `localizing ${file.name}…`;
  try {
    const bytes = await file.arrayBuffer();
    const r = await api(`/v1/maps/${encodeURIComponent(st.map)}/localize?pose=true&k=10`, {
      method: 'POST', headers: { 'content-type': 'application/octet-stream' }, body: bytes,
    });
    showAnswer(await r.json());
  } catch (e) {
    message(`${file.name}: ${e.message}`);
  }
  redraw();
}

async function loadMap(name, keepView) {
  st.map = name;
  st.answer = null; st.hover = -1; st.selected = -1;
  for (const b of $('maps').children) b.classList.toggle('on', b.dataset.map === name);
  history.replaceState(null, '', `#map=${encodeURIComponent(name)}`);
  const t = performance.now();
  const r = await api(`/v1/maps/${encodeURIComponent(name)}/points`);
  const p = parsePoints(await r.arrayBuffer());
  Object.assign(st, { n: p.n, ids: p.ids, x: p.x, y: p.y, sess: p.sess, sessions: p.sessions, origin: p.origin });
  st.lastId = p.n ? p.ids[p.n - 1] : 0;
  upload();
  if (!keepView) fit();
  legend();
  draw();
  st.loadMs = performance.now() - t;
}

// New places of the open map (ids only grow): append them; a smaller count (a deletion) reloads.
async function poll() {
  if (!st.map || document.hidden) return;
  try {
    const m = await (await api(`/v1/maps/${encodeURIComponent(st.map)}`)).json();
    if (m.places < st.n) { await loadMap(st.map, true); return; }
    if (m.places === st.n) return;
    const r = await api(`/v1/maps/${encodeURIComponent(st.map)}/points?after=${st.lastId}`);
    const p = parsePoints(await r.arrayBuffer());
    if (!p.n) return;
    const sidx = p.sessions.map((s) => { let i = st.sessions.indexOf(s); if (i < 0) { st.sessions.push(s); i = st.sessions.length - 1; } return i; });
    const cat = (A, a, b) => { const o = new A(a.length + b.length); o.set(a); o.set(b, a.length); return o; };
    const dx = p.origin[0] - st.origin[0], dy = p.origin[1] - st.origin[1];
    st.ids = cat(Float64Array, st.ids, p.ids);
    st.x = cat(Float32Array, st.x, p.x.map((v) => v + dx));
    st.y = cat(Float32Array, st.y, p.y.map((v) => v + dy));
    st.sess = cat(Uint32Array, st.sess, p.sess.map((s) => sidx[s]));
    st.n += p.n;
    st.lastId = st.ids[st.n - 1];
    upload(); legend(); redraw();
  } catch (e) {
    message(e.message);
  }
}

async function start() {
  if (!initGL()) return;
  const v = $('gl');
  let drag = null;
  v.addEventListener('mousedown', (e) => { drag = { x: e.clientX, y: e.clientY, moved: false }; });
  window.addEventListener('mouseup', (e) => {
    if (drag && !drag.moved) {
      const r = $('view').getBoundingClientRect();
      const i = pick(e.clientX - r.left, e.clientY - r.top, 10);
      if (i >= 0) openPlace(i);
    } else if (drag) {
      redraw();
    }
    drag = null;
  });
  let tipFor = -1;
  // a pan or zoom moves the places from under the hover label: it goes until the next hover
  const unhover = () => {
    $('tip').hidden = true; tipFor = -1;
    if (st.hover >= 0) { st.hover = -1; redrawOverlay(); }
  };
  v.addEventListener('mousemove', (e) => {
    const r = $('view').getBoundingClientRect();
    if (drag) {
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 2) { drag.moved = true; unhover(); }
      st.cx -= dx / st.ppm; st.cy += dy / st.ppm;
      drag.x = e.clientX; drag.y = e.clientY;
      preview();
      return;
    }
    const i = pick(e.clientX - r.left, e.clientY - r.top, 8);
    const tip = $('tip');
    if (i !== st.hover) { st.hover = i; redrawOverlay(); }
    if (i < 0) { tip.hidden = true; tipFor = -1; return; }
    tip.style.left = `${e.clientX - r.left + 14}px`; tip.style.top = `${e.clientY - r.top + 10}px`;
    tip.hidden = false;
    if (tipFor === i) return;
    tipFor = i;
    const id = st.ids[i];
    tip.textContent = `place ${id} · ${st.sessions[st.sess[i]]}`;
    place(id).then((p) => { if (tipFor === i) tip.textContent = `place ${p.id} · session ${p.session} · sequence ${p.sequence} · vehicle ${p.vehicle || '—'}`; })
      .catch(() => {});
  });
  v.addEventListener('wheel', (e) => {
    e.preventDefault();
    unhover();
    const r = $('view').getBoundingClientRect();
    const [mx, my] = toMap(e.clientX - r.left, e.clientY - r.top);
    const f = Math.exp(-e.deltaY * 0.0015);
    st.ppm = Math.min(2000, Math.max(1e-4, st.ppm * f));
    const [nx, ny] = toMap(e.clientX - r.left, e.clientY - r.top);
    st.cx += mx - nx; st.cy += my - ny;
    preview();
  }, { passive: false });
  window.addEventListener('resize', redraw);
  $('close').addEventListener('click', () => { $('panel').hidden = true; st.selected = -1; redrawOverlay(); });
  $('scan').addEventListener('change', (e) => { const f = e.target.files[0]; if (f) localize(f); e.target.value = ''; });
  const main = $('view');
  main.addEventListener('dragover', (e) => { e.preventDefault(); $('drop').hidden = false; });
  main.addEventListener('dragleave', (e) => { if (e.target === $('drop')) $('drop').hidden = true; });
  main.addEventListener('drop', (e) => {
    e.preventDefault(); $('drop').hidden = true;
    const f = e.dataTransfer.files[0];
    if (f) localize(f);
  });
  try {
    st.maps = (await (await api('/v1/maps')).json()).maps;
    const nav = $('maps');
    for (const m of st.maps) {
      const b = document.createElement('button');
      b.type = 'button'; b.dataset.map = m.name;
      b.textContent = `${m.name} (${m.places.toLocaleString('en')})`;
      b.addEventListener('click', () => loadMap(m.name).catch((e) => message(e.message)));
      nav.append(b);
    }
    const want = decodeURIComponent((location.hash.match(/map=([^&]+)/) || [])[1] || '');
    const first = st.maps.find((m) => m.name === want) || st.maps[0];
    if (first) await loadMap(first.name); else { $('status').textContent = 'no maps yet'; $('status').dataset.drawn = '0'; }
  } catch (e) {
    message(e.message);
  }
  setInterval(poll, POLL_MS);
}

// For people and tests alike: where a place is on screen (CSS pixels in the viewport).
window.overlapd = {
  state: st,
  screenOf(id) {
    const i = st.ids.indexOf(id);
    if (i < 0) return null;
    const r = $('view').getBoundingClientRect();
    const [x, y] = toScreen(st.x[i], st.y[i]);
    return { x: r.left + x, y: r.top + y };
  },
};

start();
