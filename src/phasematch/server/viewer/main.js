// The viewer: a source clip (from the bundle, or a BVH file read here) streamed window by
// window to POST /v1/match like a game client, and the target playing the answers.

import { ApiError, getJson, getMotion, postEmbed, postMatch } from "./api.js";
import { BvhError, parseBvh } from "./bvh.js";
import { heading, makeTrack, placePose, poseAt, rootGround } from "./motion.js";
import { Camera, drawPhases, drawScene } from "./render.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const COSTS = [["phase", "#2e86c1"], ["pose", "#e67e22"], ["frequency", "#27ae60"], ["speed", "#8e44ad"]];
const TRAIL = 900, MARKS = 120;

const state = {
  info: null,  // GET /v1/databases
  tables: new Map(),  // database -> GET /v1/databases/{database}/clips
  clips: new Map(),  // "database/index" -> {track, phase, amplitude}
  source: null,  // {character, name, fps, joints, track, raw: its positions as sent (not Y-up)}
  target: null,  // database name
  frame: 0,  // the source frame now, fractional
  playing: false,
  stream: null,
  epoch: 0,  // answers of an abandoned stream are dropped
  camera: new Camera(),
  matches: 0,
};
window.phasematchViewer = state;  // for a look from the console (and the tests)

// ------------------------------------------------------------------ messages

function showError(message) {
  const box = $("message");
  box.textContent = message;
  box.hidden = false;
  setPlaying(false);
}

function clearError() { $("message").hidden = true; $("message").textContent = ""; }

function describe(exc) {
  return exc instanceof ApiError || exc instanceof BvhError ? exc.message : `unexpected error: ${exc?.message ?? exc}`;
}

window.addEventListener("unhandledrejection", (e) => showError(describe(e.reason)));
window.addEventListener("error", (e) => showError(describe(e.error ?? e.message)));

// ------------------------------------------------------------------ loading

async function table(database) {
  if (!state.tables.has(database)) {
    state.tables.set(database, await getJson(`/v1/databases/${encodeURIComponent(database)}/clips`, `clips of ${database}`));
  }
  return state.tables.get(database);
}

async function clip(database, index) {
  const key = `${database}/${index}`;
  if (!state.clips.has(key)) {
    const [info, m] = await Promise.all([table(database), getMotion(database, index)]);
    const { positions, phase, amplitude } = m.arrays;
    const [frames, joints] = positions.shape;
    state.clips.set(key, {
      name: m.clip, raw: positions.data, phase: phase.data, amplitude: amplitude.data, L: amplitude.shape[1],
      track: makeTrack({ data: positions.data, frames, joints, fps: m.fps, parents: m.parents, info: info.skeleton_info }),
      joints: m.joints,
    });
  }
  return state.clips.get(key);
}

async function useBundleClip(character, index) {
  const c = await clip(character, index);
  setSource({ character, name: c.name, fps: c.track.fps, joints: c.joints, track: c.track, raw: c.raw });
}

async function useBvhFile(file) {
  let parsed;
  try {
    parsed = parseBvh(await file.text());
  } catch (exc) {
    throw exc instanceof BvhError ? new BvhError(`${file.name}: ${exc.message}`) : exc;
  }
  const same = (a, b) => a.length === b.length && a.every((x, i) => x === b[i]);
  const character = Object.keys(state.info.characters).find((c) => same(state.info.characters[c].joints, parsed.names));
  if (!character) {
    const known = Object.entries(state.info.characters).map(([c, v]) => `${c}: ${v.joints.length} joints`).join(", ");
    throw new BvhError(`${file.name}: its ${parsed.names.length} joints (${parsed.names.slice(0, 3).join(", ")}, ...) match no character of this bundle (${known})`);
  }
  const info = await table(character);
  const track = makeTrack({ data: parsed.positions, frames: parsed.frames, joints: parsed.names.length, fps: parsed.fps, parents: parsed.parents, info: info.skeleton_info });
  $("source-character").value = character;
  if (character === state.target) fillTargets(character);  // the file's own character: play another
  setSource({ character, name: file.name, fps: parsed.fps, joints: parsed.names, track, raw: parsed.positions });
}

function setSource(source) {
  state.source = source;
  $("scrub").max = String(source.track.frames - 1);
  $("source-caption").textContent = `source: ${source.character} · ${source.name} · ${source.track.frames} frames at ${source.fps.toFixed(4).replace(/\.?0+$/, "")} fps`;
  restart(0);
}

// ------------------------------------------------------------------ the stream

function restart(frame) {
  state.epoch++;
  state.frame = frame;
  state.stream = { continuation: null, segments: [], pending: false, at: Math.floor(frame), seen: Math.floor(frame) - 1,
                   trail: { source: [], target: [] }, marks: { source: [], target: [] }, down: { source: null, target: null }, facing: {}, footfalls: [] };
  requestSegment();
}

// A segment's frames are output frames at the source character's rate (the server matches
// at that rate); `ratio` source frames pass per output frame (1 but for a BVH file at
// another rate, which the server resamples).
function coveredUntil(stream) {
  const last = stream.segments[stream.segments.length - 1];
  return last ? last.start + last.frames.length * last.ratio : stream.at;
}

// The source frames that end at `now`: one second at the character's rate and two more for
// the edge velocities (the server's window_tail), or as many as the clip has from its start
// (the server completes the second before a stream's first frames).
function sourceWindow(now) {
  const { track, character, fps } = state.source, ch = state.info.characters[character];
  const want = Math.ceil(((ch.window + 1) * fps) / ch.fps) + 1, J = track.joints, raw = state.source.raw;
  const last = Math.min(Math.max(now, 0), track.frames - 1), first = Math.max(last - want + 1, 0);
  const n = last - first + 1;
  return { positions: raw.slice(first * J * 3, (last + 1) * J * 3), frames: n, joints: J };
}

async function requestSegment() {
  const stream = state.stream, epoch = state.epoch;
  if (!state.source || !state.target || stream.pending || stream.failed) return;
  const start = coveredUntil(stream);
  if (start >= state.source.track.frames) return;
  stream.pending = true;
  try {
    const w = sourceWindow(Math.round(start)), { character, fps, joints } = state.source;
    const header = { character, database: state.target, fps, joints, continuation: stream.continuation, frequency_scaling: $("scaling").checked };
    let answer;
    try {
      answer = await postMatch(header, w.positions, w.frames, w.joints);
    } catch (exc) {
      // An expired token (paused longer than its TTL, or the server reloaded) ends a
      // stream: start a new one from here, as a game client would.
      if (!(exc instanceof ApiError && exc.code === "bad_token" && header.continuation)) throw exc;
      answer = await postMatch({ ...header, continuation: null }, w.positions, w.frames, w.joints);
    }
    const embed = await postEmbed(character, fps, joints, w.positions, w.frames, w.joints);
    if (epoch !== state.epoch) return;
    state.matches++;
    const r = answer.results[0], target = await clip(state.target, r.clip_index);
    if (epoch !== state.epoch) return;
    stream.continuation = answer.continuation;
    const ratio = fps / state.info.characters[character].fps;
    stream.segments.push({ start, ratio, frames: r.frames, clipIndex: r.clip_index, clip: r.clip, rate: r.playback_rate, cost: r.cost,
                           query: answer.query, embed, target, place: placement(stream, target.track, r.frames[0]) });
  } catch (exc) {
    if (epoch !== state.epoch) return;
    stream.failed = true;
    showError(describe(exc));
  } finally {
    if (epoch === state.epoch) stream.pending = false;
  }
}

// Where a new segment goes: its first frame where the last one ended (one frame on, at the
// last frame's root velocity), turned to the same heading. The first segment stays put.
function placement(stream, track, firstFrame) {
  const first = poseAt(track, firstFrame), pivot = rootGround(track, first);
  const last = stream.segments[stream.segments.length - 1];
  if (!last) return { yaw: 0, pivot, to: pivot };
  const n = last.frames.length, end = targetPose(last, n - 1), before = targetPose(last, Math.max(n - 2, 0));
  const a = rootGround(last.target.track, end), b = rootGround(last.target.track, before);
  return { yaw: heading(last.target.track, end) - heading(track, first), pivot, to: [2 * a[0] - b[0], 2 * a[1] - b[1]] };
}

function clipFrame(segment, k) {
  const f = segment.frames, i = Math.min(Math.floor(k), f.length - 1), w = k - i;
  const next = i + 1 < f.length ? f[i + 1] : f[i] + segment.rate;
  return f[i] + w * (next - f[i]);
}

function targetPose(segment, k) {
  return placePose(poseAt(segment.target.track, clipFrame(segment, k)), segment.place);
}

function segmentAt(stream, frame) {
  return stream.segments.find((s) => frame >= s.start && frame < s.start + s.frames.length * s.ratio) ?? null;
}

// ------------------------------------------------------------------ playback

function setPlaying(on) {
  state.playing = on && !!state.source;
  $("play").textContent = state.playing ? "Pause" : "Play";
}

function advance(dt) {
  const stream = state.stream, source = state.source;
  if (!stream || !source) return;
  if (state.playing) {
    const end = coveredUntil(stream);
    if (end >= source.track.frames && state.frame >= end - 1) {
      restart(0);  // the clip is over: play it again, as a new stream
      return;
    }
    // Never past what the target has been told to play: the clock waits for the answer.
    state.frame = Math.max(stream.at, Math.min(state.frame + dt * source.fps * Number($("speed").value), end - 1e-3));
    $("scrub").value = String(Math.floor(state.frame));
    if (state.frame >= end - 2) requestSegment();  // the window that ends at `end` is known already
  }
  for (let f = stream.seen + 1; f <= Math.floor(state.frame); f++) record(stream, f);
  stream.seen = Math.max(stream.seen, Math.floor(state.frame));
}

// Trails and footfalls, once per source frame played.
function record(stream, f) {
  const seg = segmentAt(stream, f);
  if (!seg) return;
  const src = state.source.track, sp = poseAt(src, f), k = (f - seg.start) / seg.ratio, tp = targetPose(seg, k);
  const cf = Math.round(clipFrame(seg, k)), tt = seg.target.track;
  for (const [who, track, pose, i] of [["source", src, sp, f], ["target", tt, tp, Math.min(Math.max(cf, 0), tt.frames - 1)]]) {
    const trail = stream.trail[who];
    trail.push(rootGround(track, pose));
    if (trail.length > TRAIL) trail.shift();
    const down = track.contacts.map((c) => c[i]), before = stream.down[who];
    down.forEach((d, foot) => {
      if (d && before && !before[foot]) {
        const j = track.info.feet[foot];
        stream.marks[who].push({ x: pose[3 * j], z: pose[3 * j + 2], foot, frame: f });
        stream.footfalls.push({ who, foot, frame: f });
      }
    });
    if (stream.marks[who].length > MARKS) stream.marks[who].shift();
    stream.down[who] = down;
  }
}

// ------------------------------------------------------------------ drawing

function scene(who, track, pose, color) {
  const stream = state.stream;
  stream.facing[who] ??= heading(track, pose);  // the first pose drawn of this stream
  return { pose, parents: track.parents, above: aboveRoot(track), root: rootGround(track, pose), facing: stream.facing[who], height: track.height, ground: track.ground, color,
           trail: stream.trail[who], marks: stream.marks[who].map((m) => ({ ...m, age: state.frame - m.frame })) };
}

// The joints above the character root (the human data's joint_Root, on the ground under
// the hips): no part of the body, so their bones are not drawn.
function aboveRoot(track) {
  if (!track.above) {
    track.above = new Set();
    for (let j = track.parents[track.info.root]; j >= 0; j = track.parents[j]) track.above.add(j);
  }
  return track.above;
}

function draw() {
  const stream = state.stream, source = state.source;
  if (!stream || !source) return;
  const f = state.frame, seg = segmentAt(stream, Math.floor(f));
  drawScene($("source-canvas").getContext("2d"), state.camera, scene("source", source.track, poseAt(source.track, f), "#1f4e79"));
  let tphase = null, sphase = null;
  if (seg) {
    const k = (f - seg.start) / seg.ratio, tt = seg.target.track, i = Math.min(Math.max(Math.round(clipFrame(seg, k)), 0), tt.frames - 1);
    drawScene($("target-canvas").getContext("2d"), state.camera, scene("target", tt, targetPose(seg, k), "#a04000"));
    const L = seg.target.L, amp = (a, at) => Array.from({ length: L }, (_, l) => [a[at + 2 * l], a[at + 2 * l + 1]]);
    tphase = { phase: seg.target.phase[i], amplitude: amp(seg.target.amplitude, i * L * 2) };
    sphase = { phase: seg.embed.phase_now + (seg.embed.frequency * (f - seg.start)) / source.fps, amplitude: seg.embed.amplitude };
    $("target-caption").textContent = `target: ${state.target} · ${seg.clip} · frame ${clipFrame(seg, k).toFixed(1)} · rate ${seg.rate.toFixed(2)}×`;
    const c = seg.cost;
    $("segment").textContent = `segment at source frame ${Math.round(seg.start)}: ${seg.clip} (clip ${seg.clipIndex}), frames ${seg.frames[0].toFixed(1)} → ${seg.frames[seg.frames.length - 1].toFixed(1)}, `
      + `playback rate ${seg.rate.toFixed(2)}; cost ${c.total.toFixed(3)} = phase ${c.phase.toFixed(3)} + pose ${c.pose.toFixed(3)} + frequency ${c.frequency.toFixed(3)} + speed ${(c.speed ?? 0).toFixed(3)}; `
      + `query ${seg.query.frequency.toFixed(2)} Hz, code ${seg.query.code}`;
  }
  drawPhases($("phases").getContext("2d"), sphase, tphase);
  drawTimeline();
}

function drawTimeline() {
  const ctx = $("timeline").getContext("2d"), { width, height } = ctx.canvas, stream = state.stream, n = state.source.track.frames;
  const x = (f) => (f / n) * width, top = 16, bar = height - 2 * top;
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, width, height);
  const maxCost = Math.max(1e-9, ...stream.segments.map((s) => s.cost.total));
  for (const s of stream.segments) {
    const x0 = x(s.start), w = Math.max(1, x(s.start + s.frames.length * s.ratio) - x0);
    ctx.fillStyle = `hsl(${hash(s.clip) % 360} 45% 88%)`;
    ctx.fillRect(x0, top, w, bar);
    let y = top + bar;
    for (const [term, color] of COSTS) {  // the cost terms, stacked, on one scale
      const h = (bar * (s.cost[term] ?? 0)) / maxCost;
      ctx.fillStyle = color;
      ctx.fillRect(x0 + w * 0.2, y - h, w * 0.6, h);
      y -= h;
    }
    ctx.strokeStyle = "#888";
    ctx.strokeRect(x0 + 0.5, top + 0.5, w - 1, bar - 1);
  }
  for (const e of stream.footfalls) {  // footfall ticks: source above, target below
    ctx.fillStyle = e.foot % 2 ? "#c0392b" : "#2471a3";
    ctx.fillRect(x(e.frame), e.who === "source" ? 2 : height - top + 2, 2, top - 4);
  }
  ctx.fillStyle = "#000";
  ctx.fillRect(x(state.frame), 0, 1, height);
}

function hash(text) { let h = 7; for (const c of text) h = (h * 31 + c.charCodeAt(0)) >>> 0; return h; }

let last = null;
function tick(now) {
  const dt = last === null ? 0 : Math.min((now - last) / 1000, 0.1);
  last = now;
  advance(dt);
  draw();
  requestAnimationFrame(tick);
}

// ------------------------------------------------------------------ controls

function fillSelect(select, entries, chosen) {
  select.replaceChildren(...entries.map(([value, label]) => new Option(label, value)));
  if (chosen !== undefined && entries.some(([v]) => v === String(chosen))) select.value = String(chosen);
}

async function fillClips(character, chosen) {
  const t = await table(character);
  const byName = t.clips.find((c) => c.name === chosen);
  fillSelect($("source-clip"), t.clips.map((c) => [String(c.index), `${c.name} (${c.frames})`]), byName ? byName.index : chosen ?? 0);
}

function fillTargets(source, chosen) {
  const names = Object.keys(state.info.databases);
  fillSelect($("target"), names.map((n) => [n, n]), chosen ?? names.find((n) => n !== source) ?? names[0]);
  state.target = $("target").value;
}

function guarded(fn) {
  return async (...args) => {
    clearError();
    try { await fn(...args); } catch (exc) { showError(describe(exc)); }
  };
}

function wireControls() {
  $("play").addEventListener("click", () => {
    if (state.stream?.failed) { clearError(); restart(state.frame); }
    setPlaying(!state.playing);
  });
  $("scrub").addEventListener("input", () => restart(Number($("scrub").value)));
  $("source-character").addEventListener("change", guarded(async () => {
    await fillClips($("source-character").value);
    await useBundleClip($("source-character").value, Number($("source-clip").value));
  }));
  $("source-clip").addEventListener("change", guarded(() => useBundleClip($("source-character").value, Number($("source-clip").value))));
  $("target").addEventListener("change", guarded(async () => { state.target = $("target").value; await table(state.target); restart(state.frame); }));
  $("bvh-file").addEventListener("change", guarded(async () => {
    const file = $("bvh-file").files[0];
    $("bvh-file").value = "";  // so that opening the same file again (after a fix) loads it
    if (file) await useBvhFile(file);
  }));
  for (const id of ["source-canvas", "target-canvas"]) {
    const canvas = $(id);
    canvas.addEventListener("pointerdown", (e) => {
      canvas.setPointerCapture(e.pointerId);
      let x = e.clientX, y = e.clientY;
      const move = (m) => { state.camera.orbit(m.clientX - x, m.clientY - y); x = m.clientX; y = m.clientY; };
      canvas.addEventListener("pointermove", move);
      canvas.addEventListener("pointerup", () => canvas.removeEventListener("pointermove", move), { once: true });
    });
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); state.camera.zoomBy(Math.exp(e.deltaY * 0.001)); }, { passive: false });
  }
}

async function start() {
  wireControls();
  requestAnimationFrame(tick);
  state.info = await getJson("/v1/databases", "the bundle's databases");
  const characters = Object.keys(state.info.characters);
  const source = characters.includes(params.get("source")) ? params.get("source") : characters[0];
  fillSelect($("source-character"), characters.map((c) => [c, c]), source);
  fillTargets(source, params.get("target"));
  await table(state.target);
  await fillClips(source, params.get("clip") ?? undefined);
  await useBundleClip(source, Number($("source-clip").value));
  $("bundle").textContent = `bundle ${state.info.bundle.slice(0, 12)}`;
  if (params.get("autoplay") !== "0") setPlaying(true);
}

guarded(start)();
