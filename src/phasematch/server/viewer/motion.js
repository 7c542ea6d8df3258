// Joint-position tracks: a clip's global positions (frames x joints x 3, float32) turned
// Y-up, sampled at fractional frames, with the ground heading and footfalls a viewer needs.

// Positions with `upAxis` vertical -> Y-up, keeping the handedness (a plain axis swap
// would mirror the character).
export function toYUp(data, upAxis) {
  if (upAxis === 1) return data;
  const out = new Float32Array(data.length);
  for (let i = 0; i < data.length; i += 3) {
    const x = data[i], y = data[i + 1], z = data[i + 2];
    if (upAxis === 2) { out[i] = x; out[i + 1] = z; out[i + 2] = -y; } else { out[i] = y; out[i + 1] = x; out[i + 2] = -z; }
  }
  return out;
}

export function makeTrack({ data, frames, joints, fps, parents, info }) {
  const track = { data: toYUp(data, info.up_axis), frames, joints, fps, parents, info };
  let lo = Infinity, hi = -Infinity;
  for (let i = 1; i < track.data.length; i += 3) { lo = Math.min(lo, track.data[i]); hi = Math.max(hi, track.data[i]); }
  track.ground = lo;
  track.height = Math.max(hi - lo, 1e-6);
  track.contacts = footContacts(track);
  return track;
}

// The pose at a fractional frame (linear between the two neighbours), as a new array.
export function poseAt(track, frame) {
  const f = Math.min(Math.max(frame, 0), track.frames - 1);
  const a = Math.floor(f), b = Math.min(a + 1, track.frames - 1), w = f - a, n = track.joints * 3;
  const out = new Float32Array(n);
  for (let i = 0; i < n; i++) out[i] = (1 - w) * track.data[a * n + i] + w * track.data[b * n + i];
  return out;
}

// Facing angle about Y: the ground-projected mean of the left-minus-right vectors of the
// skeleton's joint pairs, turned a quarter. Only differences of headings are used.
export function heading(track, pose) {
  let sx = 0, sz = 0;
  for (const [l, r] of track.info.pairs) { sx += pose[3 * l] - pose[3 * r]; sz += pose[3 * l + 2] - pose[3 * r + 2]; }
  return Math.atan2(-sz, sx);
}

// Per frame and foot, 1 where the foot is down, by the rule of the product's cadence
// measure (phasematch.evaluation.cadence.foot_contacts): in the lowest 35% of the foot's
// height range (5th to 95th percentile) and slower than 35% of its 95th-percentile speed.
function footContacts(track) {
  const { frames, joints, data, fps } = track;
  const percentile = (values, q) => { const s = Float64Array.from(values).sort(); return s[Math.min(s.length - 1, Math.floor((q / 100) * (s.length - 1)))]; };
  return track.info.feet.map((j) => {
    const height = new Float64Array(frames), speed = new Float64Array(frames);
    for (let f = 0; f < frames; f++) {
      const i = 3 * (f * joints + j), p = 3 * (Math.max(f - 1, 0) * joints + j);
      height[f] = data[i + 1];
      speed[f] = Math.hypot(data[i] - data[p], data[i + 1] - data[p + 1], data[i + 2] - data[p + 2]) * fps;
    }
    const lo = percentile(height, 5), hi = percentile(height, 95), fast = percentile(speed, 95);
    const out = new Uint8Array(frames);
    for (let f = 0; f < frames; f++) out[f] = height[f] <= lo + 0.35 * Math.max(hi - lo, 1e-9) && speed[f] <= 0.35 * fast ? 1 : 0;
    return out;
  });
}

// A rigid motion on the ground: rotate by `yaw` about Y around `pivot`, then move to `to`.
export function placePose(pose, { yaw, pivot, to }) {
  const c = Math.cos(yaw), s = Math.sin(yaw), out = new Float32Array(pose.length);
  for (let i = 0; i < pose.length; i += 3) {
    const x = pose[i] - pivot[0], z = pose[i + 2] - pivot[1];
    out[i] = x * c + z * s + to[0];
    out[i + 1] = pose[i + 1];
    out[i + 2] = -x * s + z * c + to[1];
  }
  return out;
}

export function rootGround(track, pose) {
  const r = track.info.root;
  return [pose[3 * r], pose[3 * r + 2]];
}
