// The server's HTTP API as the viewer uses it (docs/api.md). Every failure becomes an
// ApiError whose message is one readable sentence for the page.

export class ApiError extends Error {
  constructor(message, code = null) { super(message); this.code = code; }
}

async function refusal(response, what) {
  // The server answers {error, detail} on every refusal; anything else is shown as it came.
  let text = await response.text(), code = null;
  try {
    const body = JSON.parse(text);
    if (body && body.error) { code = body.error; text = `${body.error}: ${body.detail}`; }
  } catch { /* not JSON: keep the text */ }
  return new ApiError(`${what}: the server answered ${response.status} (${text.slice(0, 300)})`, code);
}

async function send(url, options, what) {
  let response;
  try {
    response = await fetch(url, options);
  } catch (exc) {
    throw new ApiError(`${what}: cannot reach the server (${exc.message})`);
  }
  if (!response.ok) throw await refusal(response, what);
  return response;
}

export async function getJson(url, what) {
  return (await send(url, {}, what)).json();
}

const MOTION_MAGIC = "PMM1";

// GET .../clips/{clip}/motion in the binary form: a JSON header, then float32 arrays that
// start 4-byte aligned, viewed in place.
export async function getMotion(database, clip) {
  const url = `/v1/databases/${encodeURIComponent(database)}/clips/${encodeURIComponent(clip)}/motion?format=binary`;
  const what = `motion of clip ${clip} of ${database}`;
  const buffer = await (await send(url, {}, what)).arrayBuffer();
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, Math.min(4, buffer.byteLength)));
  if (buffer.byteLength < 8 || magic !== MOTION_MAGIC) throw new ApiError(`${what}: not a PMM1 answer`);
  const n = view.getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 8, n)));
  let offset = 8 + n;
  const arrays = {};
  for (const { name, shape } of header.arrays) {
    const count = shape.reduce((a, b) => a * b, 1);
    if (offset + 4 * count > buffer.byteLength) throw new ApiError(`${what}: array ${name} is cut short`);
    arrays[name] = { data: new Float32Array(buffer, offset, count), shape };
    offset += 4 * count;
  }
  return { ...header, arrays };
}

// POST /v1/match with the binary body: PMB1, header length, JSON header, float32 positions.
export async function postMatch(header, positions, frames, joints) {
  const head = new TextEncoder().encode(JSON.stringify({ ...header, frames, joint_count: joints }));
  const body = new ArrayBuffer(8 + head.length + positions.length * 4);
  const view = new DataView(body);
  [..."PMB1"].forEach((c, i) => view.setUint8(i, c.charCodeAt(0)));
  view.setUint32(4, head.length, true);
  new Uint8Array(body, 8, head.length).set(head);
  const at = 8 + head.length;  // any offset: DataView writes unaligned little-endian floats
  for (let i = 0; i < positions.length; i++) view.setFloat32(at + 4 * i, positions[i], true);
  const response = await send("/v1/match", {
    method: "POST", headers: { "Content-Type": "application/octet-stream" }, body,
  }, "match");
  return response.json();
}

export async function postEmbed(character, fps, joints, positions, frames, count) {
  const rows = [];
  for (let f = 0; f < frames; f++) {
    const row = [];
    for (let j = 0; j < count; j++) {
      const k = 3 * (f * count + j);
      row.push([positions[k], positions[k + 1], positions[k + 2]]);
    }
    rows.push(row);
  }
  const response = await send("/v1/embed", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ character, fps, joints, positions: rows }),
  }, "embed");
  return response.json();
}
