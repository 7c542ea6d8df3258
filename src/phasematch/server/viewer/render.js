// A perspective camera and line drawing on a 2D canvas: ground grid, root trail, footfall
// marks and the skeleton's bones. Y is up; lengths are in the character's own units.

const NEAR = 1e-3;  // of the camera distance: lines are clipped in front of the camera

export class Camera {
  // yaw is relative to each panel's `facing` (its character's heading when its stream
  // began): both characters start seen from the same side, three quarters from the front.
  constructor() { this.yaw = Math.PI / 2 - 0.6; this.pitch = 0.35; this.zoom = 1; }

  orbit(dx, dy) {
    this.yaw -= dx * 0.01;
    this.pitch = Math.min(1.45, Math.max(-0.1, this.pitch + dy * 0.01));
  }

  zoomBy(factor) { this.zoom = Math.min(8, Math.max(0.2, this.zoom * factor)); }

  // The view of a character of `height` whose ground position is `target`.
  view(target, height, ground, width, heightPx, facing) {
    const d = 3.2 * height * this.zoom, cp = Math.cos(this.pitch), yaw = this.yaw + facing;
    const look = [target[0], ground + 0.45 * height, target[1]];
    const eye = [look[0] + d * cp * Math.sin(yaw), look[1] + d * Math.sin(this.pitch), look[2] + d * cp * Math.cos(yaw)];
    const f = normalize(sub(look, eye)), r = normalize(cross(f, [0, 1, 0])), u = cross(r, f);
    return { eye, f, r, u, near: NEAR * d, focal: heightPx / (2 * Math.tan(0.45)), cx: width / 2, cy: heightPx / 2 };
  }
}

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
function normalize(v) { const n = Math.hypot(...v) || 1; return [v[0] / n, v[1] / n, v[2] / n]; }

function toCamera(v, p) { const d = sub(p, v.eye); return [dot(d, v.r), dot(d, v.u), dot(d, v.f)]; }
function project(v, c) { return [v.cx + (v.focal * c[0]) / c[2], v.cy - (v.focal * c[1]) / c[2]]; }

// One 3D segment, clipped at the near plane.
function line(ctx, v, a, b) {
  let p = toCamera(v, a), q = toCamera(v, b);
  if (p[2] < v.near && q[2] < v.near) return;
  if (p[2] < v.near || q[2] < v.near) {
    const t = (v.near - p[2]) / (q[2] - p[2]), m = [0, 1, 2].map((k) => p[k] + t * (q[k] - p[k]));
    if (p[2] < v.near) p = m; else q = m;
  }
  const s = project(v, p), e = project(v, q);
  ctx.moveTo(s[0], s[1]);
  ctx.lineTo(e[0], e[1]);
}

function niceStep(x) {
  const p = 10 ** Math.floor(Math.log10(x)), m = x / p;
  return (m < 2 ? 1 : m < 5 ? 2 : 5) * p;
}

// scene: {pose, parents, above (joints above the character root, not drawn), root (ground xz), facing, height, ground, trail [[x, z]], marks [{x, z, foot, age}], color}
export function drawScene(ctx, camera, scene) {
  const { width, height: h } = ctx.canvas;
  ctx.fillStyle = "#f6f6f2";
  ctx.fillRect(0, 0, width, h);
  if (!scene.pose) return;
  const v = camera.view(scene.root, scene.height, scene.ground, width, h, scene.facing), g = scene.ground;
  const step = niceStep(scene.height / 2), n = 12;
  const x0 = Math.round(scene.root[0] / step) * step, z0 = Math.round(scene.root[1] / step) * step;
  ctx.strokeStyle = "#d4d4cc";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let k = -n; k <= n; k++) {
    line(ctx, v, [x0 + k * step, g, z0 - n * step], [x0 + k * step, g, z0 + n * step]);
    line(ctx, v, [x0 - n * step, g, z0 + k * step], [x0 + n * step, g, z0 + k * step]);
  }
  ctx.stroke();
  ctx.strokeStyle = scene.color;
  ctx.globalAlpha = 0.45;
  ctx.lineWidth = 2;
  ctx.beginPath();
  for (let k = 1; k < scene.trail.length; k++) line(ctx, v, [scene.trail[k - 1][0], g, scene.trail[k - 1][1]], [scene.trail[k][0], g, scene.trail[k][1]]);
  ctx.stroke();
  ctx.globalAlpha = 1;
  for (const m of scene.marks) {  // a small cross per footfall, fading with age
    const r = scene.height * 0.025;
    ctx.strokeStyle = m.foot % 2 ? "#c0392b" : "#2471a3";
    ctx.globalAlpha = Math.max(0.15, 1 - m.age / 240);
    ctx.beginPath();
    line(ctx, v, [m.x - r, g, m.z - r], [m.x + r, g, m.z + r]);
    line(ctx, v, [m.x - r, g, m.z + r], [m.x + r, g, m.z - r]);
    ctx.stroke();
  }
  ctx.globalAlpha = 1;
  const p = scene.pose, at = (j) => [p[3 * j], p[3 * j + 1], p[3 * j + 2]];
  ctx.strokeStyle = scene.color;
  ctx.lineWidth = 3;
  ctx.lineCap = "round";
  ctx.beginPath();
  scene.parents.forEach((parent, j) => { if (parent >= 0 && !scene.above.has(parent)) line(ctx, v, at(parent), at(j)); });
  ctx.stroke();
}

// One circle per manifold channel: each channel l of P(phi) = A0 cos(2 pi phi) + A1 sin(2 pi phi)
// is a_l cos(2 pi phi - theta_l), the x of a point turning on a circle of radius a_l.
export function drawPhases(ctx, source, target) {
  const { width, height } = ctx.canvas;
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, width, height);
  const L = (source || target)?.amplitude.length ?? 0;
  if (!L) return;
  const cell = Math.min(width / L, height), r = cell * 0.4;
  const biggest = Math.max(1e-9, ...[source, target].filter(Boolean).flatMap((s) => s.amplitude.map(([a, b]) => Math.hypot(a, b))));
  for (let l = 0; l < L; l++) {
    const cx = cell * (l + 0.5), cy = height / 2;
    ctx.strokeStyle = "#ccc";
    ctx.lineWidth = 1;
    ctx.beginPath();
    ctx.arc(cx, cy, r, 0, 2 * Math.PI);
    ctx.stroke();
    for (const [s, color] of [[source, "#2e86c1"], [target, "#d35400"]]) {
      if (!s) continue;
      const [a0, a1] = s.amplitude[l], a = Math.hypot(a0, a1) / biggest;
      const angle = 2 * Math.PI * s.phase - Math.atan2(a1, a0);
      ctx.fillStyle = color;
      ctx.beginPath();
      ctx.arc(cx + r * a * Math.cos(angle), cy - r * a * Math.sin(angle), 4, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
}
