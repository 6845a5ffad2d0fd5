// VoxelTTO's scene viewer: the scene's own PLY or SPZ drawn by Spark (@sparkjsdev/spark, on
// three.js), with the SH bands the head predicts (view-dependent colour).
//
// Input, set by the Python side (voxeltto.viewer):
//   window.VOXELTTO_SCENE = {meta, type, data}   the static page: data is the file, base64
//   otherwise                                    served: GET scene.json, then meta.file
// meta = {count, center [3], radius, file, type ("ply" | "spz"),
//         camera: null | {R (3x3 world-to-camera), center [3], fy, height, width}}
//
// Conventions: the scene stays in its own (OpenCV) world frame; the three.js camera is placed
// from an OpenCV camera (x right, y down, z forward) by flipping its y and z axes. The orbit
// rotates about a target in the basis of the first input camera, as the CLI's renders do.
// The page sets document.body.dataset.ready = "1" once the loaded scene has been drawn after
// Spark's first sort (the screenshot and the tests wait for it), or dataset.error on failure.
import { Matrix4, PerspectiveCamera, Scene, Vector3, WebGLRenderer } from "three";
import { SparkRenderer, SplatMesh } from "@sparkjsdev/spark";

const BG = 0x141414; // 20/255 grey, as the CLI's still images
const status = document.getElementById("status");

function fail(msg) {
  status.textContent = "error: " + msg;
  document.body.dataset.error = msg;
}

const v3 = {
  sub: (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]],
  add: (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]],
  mul: (a, s) => [a[0] * s, a[1] * s, a[2] * s],
  dot: (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2],
  cross: (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]],
  norm: (a) => {
    const l = Math.hypot(a[0], a[1], a[2]) || 1;
    return [a[0] / l, a[1] / l, a[2] / l];
  },
};

// The orbit: a target, a distance, yaw and pitch in a basis (back, right, down) taken from the
// first input camera, so that yaw = pitch = 0 is that camera's own view when the target lies on
// its optical axis at the scene centre's depth.
function homeView(meta) {
  const cam = meta.camera;
  if (!cam) {
    return { target: meta.center, dist: 2.5 * meta.radius, yaw: 0, pitch: 0, down: [0, 1, 0],
             back: [0, 0, -1], right: [1, 0, 0], fovy: (50 * Math.PI) / 180 };
  }
  const R = cam.R, eye = cam.center;
  const fwd = [R[2][0], R[2][1], R[2][2]], down = [R[1][0], R[1][1], R[1][2]];
  const dist = Math.max(v3.dot(v3.sub(meta.center, eye), fwd), 1e-3);
  return { target: v3.add(eye, v3.mul(fwd, dist)), dist, yaw: 0, pitch: 0, down, back: v3.mul(fwd, -1),
           right: v3.cross(down, fwd), fovy: 2 * Math.atan((0.5 * cam.height) / cam.fy) };
}

// OpenCV pose of the orbit: the camera's axes in the world (x right, y down, z forward) and eye.
function orbitPose(view) {
  const cp = Math.cos(view.pitch), sp = Math.sin(view.pitch), cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
  const dir = v3.add(v3.mul(v3.add(v3.mul(view.back, cy), v3.mul(view.right, sy)), cp), v3.mul(view.down, -sp));
  const eye = v3.add(view.target, v3.mul(dir, view.dist));
  const z = v3.norm(v3.sub(view.target, eye));
  const x = v3.norm(v3.cross(view.down, z)), y = v3.cross(z, x);
  return { x, y, z, eye };
}

function b64ToBytes(s) {
  const bin = atob(s), out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

async function loadScene() {
  const embed = window.VOXELTTO_SCENE;
  if (embed) return { meta: embed.meta, bytes: b64ToBytes(embed.data) };
  const meta = await (await fetch("scene.json")).json();
  const r = await fetch(meta.file);
  if (!r.ok) throw new Error(`${meta.file}: HTTP ${r.status}`);
  return { meta, bytes: new Uint8Array(await r.arrayBuffer()) };
}

async function main() {
  const canvas = document.getElementById("c");
  let renderer;
  try {
    renderer = new WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
  } catch (e) {
    fail("WebGL2 is not available in this browser (" + e.message + ")");
    return;
  }
  renderer.setClearColor(BG, 1);
  const { meta, bytes } = await loadScene();
  const scene = new Scene();
  const spark = new SparkRenderer({ renderer, sortRadial: false, enableLod: false });
  scene.add(spark);
  const mesh = new SplatMesh({ fileBytes: bytes, fileType: meta.type, fileName: meta.file });
  scene.add(mesh);
  await mesh.initialized;
  const radius = Math.max(meta.radius, 1e-6);
  const camera = new PerspectiveCamera(50, 1, 1e-3 * radius, 1e3 * radius);
  let view = homeView(meta);
  let dirty = true;

  function place() {
    const w = canvas.clientWidth | 0, h = canvas.clientHeight | 0;
    if (canvas.width !== w || canvas.height !== h) renderer.setSize(w, h, false);
    const { x, y, z, eye } = orbitPose(view);
    const basis = new Matrix4().makeBasis(new Vector3(...x), new Vector3(...y).negate(), new Vector3(...z).negate());
    camera.position.set(...eye);
    camera.quaternion.setFromRotationMatrix(basis);
    camera.fov = (view.fovy * 180) / Math.PI;
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
  }

  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; });
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan) {
      const { x, y } = orbitPose(view), s = view.dist / canvas.clientHeight;
      view.target = v3.add(view.target, v3.add(v3.mul(x, -dx * s), v3.mul(y, -dy * s)));
    } else {
      view.yaw -= dx * 0.005;
      view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + dy * 0.005));
    }
    dirty = true;
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); view.dist *= Math.exp(e.deltaY * 0.001); dirty = true; },
                          { passive: false });
  window.addEventListener("keydown", (e) => { if (e.key === "r") { view = homeView(meta); dirty = true; } });
  window.addEventListener("resize", () => { dirty = true; });
  // the page's own hook for stills and tests: orbit by (yaw, pitch) radians from home
  window.voxelttoSetView = (yaw, pitch) => {
    view = { ...homeView(meta), yaw, pitch };
    dirty = true;
    document.body.dataset.ready = "";
  };

  // Draw on demand: after a view change, and whenever Spark says a new sort order has landed
  // (onDirty). Spark sorts in a worker, so the page counts as drawn ("ready") only after frames
  // drawn with no sort pending.
  let settled = 0;
  spark.onDirty = () => { settled = 0; };
  renderer.setAnimationLoop(() => {
    if (dirty) {
      dirty = false;
      settled = 0;
      document.body.dataset.ready = "";
      place();
    }
    if (settled >= 3) return;
    renderer.render(scene, camera);
    settled = spark.sorting || spark.sortDirty ? 0 : settled + 1;
    if (settled === 3) {
      status.textContent = `${meta.count} splats`;
      document.body.dataset.ready = "1";
    }
  });
}

main().catch((e) => fail(String(e && e.message ? e.message : e)));
