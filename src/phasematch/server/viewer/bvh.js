// BVH in the browser: parse a file's text and run forward kinematics to global joint
// positions, as phasematch.motion.bvh does (position channels replace the offset; Euler
// angles compose in channel order, R = R[first] R[second] R[third]). End sites are not joints.

export class BvhError extends Error {}

const AXES = { Xrotation: 0, Yrotation: 1, Zrotation: 2 };
const POSITIONS = { Xposition: 0, Yposition: 1, Zposition: 2 };

function fail(line, message) {
  throw new BvhError(line === null ? message : `line ${line}: ${message}`);
}

function number(token, line, what) {
  const v = Number(token);
  if (token === undefined || !Number.isFinite(v)) fail(line, `${what} ${JSON.stringify(token ?? "")} is not a finite number`);
  return v;
}

export function parseBvh(text) {
  const lines = text.split(/\r?\n/);
  const names = [], parents = [], offsets = [], channels = [];
  const stack = [];  // joint indices; -1 marks an End Site block
  let pending = null, i = 0;
  while (i < lines.length && !lines[i].trim()) i++;
  if (i >= lines.length || lines[i].trim() !== "HIERARCHY") fail(i + 1, "expected 'HIERARCHY' at the start (not a BVH file?)");
  for (i++; i < lines.length; i++) {
    const t = lines[i].trim().split(/\s+/), line = i + 1;
    if (!t[0]) continue;
    if (t[0] === "ROOT" || t[0] === "JOINT") {
      if (t.length < 2) fail(line, `${t[0]} without a joint name`);
      if ((t[0] === "ROOT") !== (stack.length === 0) || (t[0] === "ROOT" && names.length)) fail(line, `${t[0]} ${t[1]} is misplaced`);
      names.push(t.slice(1).join(" "));
      parents.push(stack.length ? stack[stack.length - 1] : -1);
      offsets.push([0, 0, 0]);
      channels.push([]);
      pending = names.length - 1;
    } else if (t[0] === "End" && t[1] === "Site") {
      if (!stack.length || stack[stack.length - 1] < 0) fail(line, "End Site outside a joint");
      pending = -1;
    } else if (t[0] === "{") {
      if (pending === null) fail(line, "unexpected '{'");
      stack.push(pending);
      pending = null;
    } else if (t[0] === "}") {
      if (!stack.length) fail(line, "unbalanced '}'");
      stack.pop();
    } else if (t[0] === "OFFSET") {
      if (!stack.length) fail(line, "OFFSET outside a joint");
      const v = [1, 2, 3].map((k) => number(t[k], line, "OFFSET value"));
      if (stack[stack.length - 1] >= 0) offsets[stack[stack.length - 1]] = v;
    } else if (t[0] === "CHANNELS") {
      const j = stack[stack.length - 1];
      if (j === undefined || j < 0) fail(line, "CHANNELS outside a joint");
      const list = t.slice(2);
      if (Number(t[1]) !== list.length || (list.length !== 3 && list.length !== 6)) fail(line, `CHANNELS ${t[1]} lists ${list.length} names (need 3 or 6)`);
      const unknown = list.find((c) => !(c in AXES) && !(c in POSITIONS));
      if (unknown) fail(line, `unknown channel ${JSON.stringify(unknown)}`);
      if (list.filter((c) => c in AXES).length !== 3 || new Set(list).size !== list.length) fail(line, "a joint needs one channel per rotation axis");
      channels[j] = list;
    } else if (t[0] === "MOTION") {
      if (stack.length) fail(line, "MOTION before the hierarchy was closed (missing '}')");
      if (!names.length) fail(line, "no joints before MOTION");
      const bare = channels.findIndex((c) => !c.length);
      if (bare >= 0) fail(null, `joint ${JSON.stringify(names[bare])} has no CHANNELS`);
      return parseMotion(lines, i + 1, { names, parents, offsets, channels });
    } else {
      fail(line, `unexpected ${JSON.stringify(t[0])} in the hierarchy`);
    }
  }
  return fail(lines.length, "the file ends before the MOTION section (truncated?)");
}

function header(lines, i, label) {
  while (i < lines.length && !lines[i].trim()) i++;
  if (i >= lines.length) fail(lines.length, `the file ends before '${label}' (truncated?)`);
  const line = lines[i].trim();
  if (!line.startsWith(label)) fail(i + 1, `expected '${label}', found ${JSON.stringify(line.slice(0, 40))}`);
  return [line.slice(label.length).trim(), i + 1];
}

function parseMotion(lines, i, skeleton) {
  let value;
  [value, i] = header(lines, i, "Frames:");
  const frames = Number(value);
  if (!Number.isInteger(frames) || frames <= 0) fail(i, `frame count ${JSON.stringify(value)} is not a positive integer`);
  [value, i] = header(lines, i, "Frame Time:");
  const frameTime = number(value, i, "frame time");
  if (frameTime <= 0) fail(i, `frame time must be positive, got ${value}`);
  const width = skeleton.channels.reduce((n, c) => n + c.length, 0);
  const rows = lines.slice(i);
  while (rows.length && !rows[rows.length - 1].trim()) rows.pop();
  if (rows.length < frames) fail(null, `the file declares ${frames} frames but holds ${rows.length} (truncated?)`);
  const values = new Float64Array(frames * width);
  for (let f = 0; f < frames; f++) {
    const t = rows[f].trim().split(/\s+/);
    if (t.length !== width) fail(i + f + 1, `frame ${f} has ${t.length} values, expected ${width} (truncated?)`);
    for (let c = 0; c < width; c++) values[f * width + c] = number(t[c], i + f + 1, `frame ${f} value`);
  }
  // Rounded like phasematch.motion.bvh: 1/0.0333333 is 30 fps, not 30.00003.
  const raw = 1 / frameTime, fps = Math.abs(raw - Math.round(raw)) < 1e-3 * raw ? Math.round(raw) : raw;
  return { ...skeleton, fps, frames, positions: forwardKinematics(skeleton, values, frames, width) };
}

function axisMatrix(axis, degrees) {
  const a = (degrees * Math.PI) / 180, c = Math.cos(a), s = Math.sin(a);
  if (axis === 0) return [1, 0, 0, 0, c, -s, 0, s, c];
  if (axis === 1) return [c, 0, s, 0, 1, 0, -s, 0, c];
  return [c, -s, 0, s, c, 0, 0, 0, 1];
}

function mul(a, b) {  // 3x3, row-major
  const m = new Array(9);
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) m[3 * r + c] = a[3 * r] * b[c] + a[3 * r + 1] * b[3 + c] + a[3 * r + 2] * b[6 + c];
  return m;
}

function forwardKinematics({ parents, offsets, channels }, values, frames, width) {
  const J = parents.length, out = new Float32Array(frames * J * 3);
  const rot = new Array(J), pos = new Array(J);
  for (let f = 0; f < frames; f++) {
    let col = f * width;
    for (let j = 0; j < J; j++) {
      let r = [1, 0, 0, 0, 1, 0, 0, 0, 1];
      const t = offsets[j].slice();
      for (const c of channels[j]) {
        const v = values[col++];
        if (c in AXES) r = mul(r, axisMatrix(AXES[c], v));
        else t[POSITIONS[c]] = v;
      }
      const p = parents[j];
      if (p < 0) {
        rot[j] = r;
        pos[j] = t;
      } else {
        const g = rot[p], q = pos[p];
        rot[j] = mul(g, r);
        pos[j] = [0, 1, 2].map((k) => q[k] + g[3 * k] * t[0] + g[3 * k + 1] * t[1] + g[3 * k + 2] * t[2]);
      }
      out.set(pos[j], 3 * (f * J + j));
    }
  }
  return out;
}
