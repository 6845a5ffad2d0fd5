# ruff: noqa: E501  (the page is JavaScript in a string; its lines follow JS layout)
"""The viewer page: one HTML file with a small WebGL2 splat renderer (no external assets).

Rendering: each Gaussian is an instanced quad spanning 3 sigma of its screen-space ellipse. The
2D covariance is the EWA projection J W Sigma W^T J^T (+0.3 px^2 as in 3DGS), computed in the
vertex shader; splats are sorted far-to-near on the CPU (16-bit counting sort on view depth) and
composited with premultiplied "over" blending. Colour is the SH DC term only.

Cameras follow the project convention: OpenCV axes, world-to-camera, pixel intrinsics. The page
reads ``scene.json`` (count, centre, radius, optional first input camera) and ``scene.bin``
(see :mod:`voxeltto.viewer.pack`), or the same data embedded in the page for offline use.
"""

from __future__ import annotations

__all__ = ["PAGE_HTML"]

PAGE_HTML = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>VoxelTTO viewer</title>
<style>
html,body{margin:0;height:100%;background:#141414;overflow:hidden;font:12px sans-serif;color:#ccc}
canvas{display:block;width:100%;height:100%}
#status{position:absolute;left:8px;top:6px;pointer-events:none}
#help{position:absolute;left:8px;bottom:6px;pointer-events:none;opacity:.7}
</style></head><body>
<canvas id="c"></canvas><div id="status">loading...</div>
<div id="help">drag: orbit &middot; shift+drag / right-drag: pan &middot; wheel: zoom &middot; r: reset</div>
<script>
/*__EMBED__*/
"use strict";
const BG = [20/255, 20/255, 20/255];
const FLOATS = 13;
const status = document.getElementById("status");
function fail(msg) { status.textContent = "error: " + msg; document.body.dataset.error = msg; }

const VS = `#version 300 es
precision highp float;
in vec2 corner; in vec3 a_mean; in vec3 a_c0; in vec3 a_c1; in vec4 a_rgba;
uniform mat3 u_R; uniform vec3 u_t; uniform vec2 u_f; uniform vec2 u_c; uniform vec2 u_size;
out vec4 v_rgba; out vec2 v_d;
void main() {
  vec3 p = u_R * a_mean + u_t;
  if (p.z < 0.01) { gl_Position = vec4(0.0, 0.0, 2.0, 1.0); return; }
  mat3 S = mat3(a_c0.x, a_c0.y, a_c0.z, a_c0.y, a_c1.x, a_c1.y, a_c0.z, a_c1.y, a_c1.z);
  mat3 C = u_R * S * transpose(u_R);
  float iz = 1.0 / p.z;
  vec3 j0 = vec3(u_f.x * iz, 0.0, -u_f.x * p.x * iz * iz);
  vec3 j1 = vec3(0.0, u_f.y * iz, -u_f.y * p.y * iz * iz);
  float a = dot(j0, C * j0) + 0.3, b = dot(j0, C * j1), c = dot(j1, C * j1) + 0.3;
  float mid = 0.5 * (a + c), rad = sqrt(max(0.25 * (a - c) * (a - c) + b * b, 0.0));
  float l1 = mid + rad, l2 = max(mid - rad, 0.01);
  vec2 e1 = abs(b) > 1e-9 ? normalize(vec2(b, l1 - a)) : (a >= c ? vec2(1.0, 0.0) : vec2(0.0, 1.0));
  vec2 e2 = vec2(-e1.y, e1.x);
  vec2 px = vec2(u_f.x * p.x * iz + u_c.x, u_f.y * p.y * iz + u_c.y);
  vec2 q = px + corner.x * sqrt(l1) * e1 + corner.y * sqrt(l2) * e2;
  gl_Position = vec4(q.x / u_size.x * 2.0 - 1.0, 1.0 - q.y / u_size.y * 2.0, 0.0, 1.0);
  v_rgba = a_rgba; v_d = corner;
}`;
const FS = `#version 300 es
precision highp float;
in vec4 v_rgba; in vec2 v_d; out vec4 o;
void main() {
  float al = min(0.99, v_rgba.a * exp(-0.5 * dot(v_d, v_d)));
  if (al < 1.0 / 255.0) discard;
  o = vec4(v_rgba.rgb * al, al);
}`;

const canvas = document.getElementById("c");
const gl = canvas.getContext("webgl2", {preserveDrawingBuffer: true, antialias: false, premultipliedAlpha: true});

function compile(type, src) {
  const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}
const v3 = {
  sub: (a, b) => [a[0]-b[0], a[1]-b[1], a[2]-b[2]], add: (a, b) => [a[0]+b[0], a[1]+b[1], a[2]+b[2]],
  mul: (a, s) => [a[0]*s, a[1]*s, a[2]*s], dot: (a, b) => a[0]*b[0] + a[1]*b[1] + a[2]*b[2],
  cross: (a, b) => [a[1]*b[2]-a[2]*b[1], a[2]*b[0]-a[0]*b[2], a[0]*b[1]-a[1]*b[0]],
  norm: (a) => { const l = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0]/l, a[1]/l, a[2]/l]; },
};

function start(meta, buf) {
  if (!gl) { fail("WebGL2 is not available in this browser"); return; }
  const n = meta.count;
  const data = new Float32Array(buf);
  if (data.length !== n * FLOATS) { fail("scene.bin size does not match scene.json count"); return; }
  const prog = gl.createProgram();
  try {
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS)); gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
  } catch (e) { fail(e.message); return; }
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) { fail(gl.getProgramInfoLog(prog)); return; }
  gl.useProgram(prog);
  const vao = gl.createVertexArray(); gl.bindVertexArray(vao);
  const cb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, cb);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-3, -3, 3, -3, -3, 3, 3, 3]), gl.STATIC_DRAW);
  const lc = gl.getAttribLocation(prog, "corner");
  gl.enableVertexAttribArray(lc); gl.vertexAttribPointer(lc, 2, gl.FLOAT, false, 0, 0);
  const ib = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, ib);
  gl.bufferData(gl.ARRAY_BUFFER, data.byteLength, gl.DYNAMIC_DRAW);
  for (const [name, size, off] of [["a_mean", 3, 0], ["a_c0", 3, 3], ["a_c1", 3, 6], ["a_rgba", 4, 9]]) {
    const l = gl.getAttribLocation(prog, name);
    gl.enableVertexAttribArray(l); gl.vertexAttribPointer(l, size, gl.FLOAT, false, FLOATS * 4, off * 4);
    gl.vertexAttribDivisor(l, 1);
  }
  const U = {};
  for (const u of ["u_R", "u_t", "u_f", "u_c", "u_size"]) U[u] = gl.getUniformLocation(prog, u);
  gl.disable(gl.DEPTH_TEST); gl.enable(gl.BLEND); gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);

  // Orbit camera in the basis of the initial view (OpenCV: x right, y down, z forward).
  let view = {};
  function reset() {
    const cam = meta.camera;
    if (cam) {
      const R = cam.R, eye = cam.center;
      const fwd = [R[2][0], R[2][1], R[2][2]], down = [R[1][0], R[1][1], R[1][2]];
      const dist = Math.max(v3.dot(v3.sub(meta.center, eye), fwd), 1e-3);
      view = {target: v3.add(eye, v3.mul(fwd, dist)), dist, yaw: 0, pitch: 0, down, back: v3.mul(fwd, -1),
              right: v3.cross(down, fwd), fovy: 2 * Math.atan(0.5 * cam.height / cam.fy)};
    } else {
      view = {target: meta.center, dist: 2.5 * meta.radius, yaw: 0, pitch: 0, down: [0, 1, 0],
              back: [0, 0, -1], right: [1, 0, 0], fovy: 50 * Math.PI / 180};
    }
    dirty = true;
  }
  function pose() {
    const cp = Math.cos(view.pitch), sp = Math.sin(view.pitch), cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
    const dir = v3.add(v3.mul(v3.add(v3.mul(view.back, cy), v3.mul(view.right, sy)), cp), v3.mul(view.down, -sp));
    const eye = v3.add(view.target, v3.mul(dir, view.dist));
    const z = v3.norm(v3.sub(view.target, eye));
    const x = v3.norm(v3.cross(view.down, z)), y = v3.cross(z, x);
    return {R: [x, y, z], t: [-v3.dot(x, eye), -v3.dot(y, eye), -v3.dot(z, eye)]};
  }
  const sorted = new Float32Array(data.length), depth = new Float32Array(n);
  const keys = new Uint16Array(n), order = new Uint32Array(n), counts = new Uint32Array(65536);
  function draw() {
    const w = canvas.clientWidth | 0, h = canvas.clientHeight | 0;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const {R, t} = pose();
    const f = 0.5 * h / Math.tan(0.5 * view.fovy);
    // counting sort, far to near, on 16-bit quantized camera z
    let lo = Infinity, hi = -Infinity;
    for (let i = 0; i < n; i++) {
      const o = i * FLOATS;
      const z = R[2][0] * data[o] + R[2][1] * data[o + 1] + R[2][2] * data[o + 2] + t[2];
      depth[i] = z; if (z < lo) lo = z; if (z > hi) hi = z;
    }
    const sc = hi > lo ? 65535 / (hi - lo) : 0;
    counts.fill(0);
    for (let i = 0; i < n; i++) { keys[i] = 65535 - ((depth[i] - lo) * sc) | 0; counts[keys[i]]++; }
    for (let k = 1; k < 65536; k++) counts[k] += counts[k - 1];
    for (let i = n - 1; i >= 0; i--) order[--counts[keys[i]]] = i;
    for (let j = 0; j < n; j++) sorted.set(data.subarray(order[j] * FLOATS, order[j] * FLOATS + FLOATS), j * FLOATS);
    gl.bindBuffer(gl.ARRAY_BUFFER, ib); gl.bufferSubData(gl.ARRAY_BUFFER, 0, sorted);
    gl.viewport(0, 0, w, h);
    gl.clearColor(BG[0], BG[1], BG[2], 1); gl.clear(gl.COLOR_BUFFER_BIT);
    // uniformMatrix3fv takes column-major: columns of R are its rows transposed
    gl.uniformMatrix3fv(U.u_R, false, new Float32Array([R[0][0], R[1][0], R[2][0], R[0][1], R[1][1], R[2][1],
                                                        R[0][2], R[1][2], R[2][2]]));
    gl.uniform3fv(U.u_t, t); gl.uniform2f(U.u_f, f, f); gl.uniform2f(U.u_c, w / 2, h / 2);
    gl.uniform2f(U.u_size, w, h);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, n);
    status.textContent = n + " splats";
    document.body.dataset.ready = "1";
  }
  let dirty = true, drag = null;
  reset();
  canvas.addEventListener("mousedown", (e) => { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; });
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const {R} = pose(), s = view.dist / canvas.clientHeight;
      view.target = v3.add(view.target, v3.add(v3.mul(R[0], -dx * s), v3.mul(R[1], -dy * s)));
    } else {
      view.yaw -= dx * 0.005; view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + dy * 0.005));
    }
    dirty = true;
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.dist *= Math.exp(e.deltaY * 0.001); dirty = true; },
                          {passive: false});
  window.addEventListener("keydown", (e) => { if (e.key === "r") reset(); });
  window.addEventListener("resize", () => { dirty = true; });
  (function loop() { if (dirty) { dirty = false; draw(); } requestAnimationFrame(loop); })();
}

function b64ToBuffer(s) {
  const bin = atob(s), out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out.buffer;
}
if (window.VOXELTTO_EMBED) {
  start(window.VOXELTTO_EMBED.meta, b64ToBuffer(window.VOXELTTO_EMBED.data));
} else {
  Promise.all([fetch("scene.json").then((r) => r.json()), fetch("scene.bin").then((r) => r.arrayBuffer())])
    .then(([meta, buf]) => start(meta, buf)).catch((e) => fail(String(e)));
}
</script></body></html>
"""
