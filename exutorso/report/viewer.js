// The interactive 3D view of the report (written into report.html by view3d.py).
//
// Each run's model is a glTF binary (GLB) embedded in the page as base64 in a data block
// (a script element of type model/gltf-binary, class exutorso-model): the skin in the brace
// coloured by its facet pressure (vertex colours), the bones in the brace and the brace
// shell in place. The views stand side by side and turn together: orbiting, zooming or
// panning one moves the others the same way, so the runs are compared from one viewpoint.
// Parts can be shown and hidden and the skin made more or less transparent.
//
// Outcome, for a reader and for the tests: every panel gets data-state "ready" or
// "error"; window.exutorsoView3d = {ready, failed, errors}; an error is also written to
// the console (console.error) and shown in its panel.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const state = { ready: 0, failed: 0, errors: [], done: false };
window.exutorsoView3d = state;

const root = document.getElementById('view3d');
const blocks = Array.from(document.querySelectorAll('script.exutorso-model'));
const views = [];
let syncing = false;

function fail(panel, message) {
  state.failed += 1;
  state.errors.push(message);
  panel.dataset.state = 'error';
  const p = document.createElement('p');
  p.className = 'bad view3d-error';
  p.textContent = message;
  panel.appendChild(p);
  console.error('exutorso 3D view: ' + message);
}

function base64Bytes(text) {
  const bin = atob(text.replace(/\s+/g, ''));
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out.buffer;
}

const MATERIALS = {
  skin: () => new THREE.MeshLambertMaterial({ vertexColors: true, transparent: true, opacity: 0.6,
                                             side: THREE.DoubleSide, depthWrite: false }),
  bones: () => new THREE.MeshLambertMaterial({ color: 0xdbd6c7 }),
  brace: () => new THREE.MeshLambertMaterial({ color: 0x4073d9, transparent: true, opacity: 0.35,
                                              side: THREE.DoubleSide, depthWrite: false }),
};
const ORDER = { bones: 0, skin: 1, brace: 2 };  // the outermost last: transparent parts write no depth

function partOf(obj) {
  for (const name of Object.keys(MATERIALS)) {
    if (obj.name === name || obj.name.startsWith(name + '_') || obj.name.startsWith(name + '.')) return name;
  }
  return null;
}

function renderAll() {
  for (const v of views) v.renderer.render(v.scene, v.camera);
}

function follow(source) {
  if (syncing) return;
  syncing = true;
  for (const v of views) {
    if (v === source) continue;
    v.camera.position.copy(source.camera.position);
    v.camera.quaternion.copy(source.camera.quaternion);
    v.camera.zoom = source.camera.zoom;
    v.camera.updateProjectionMatrix();
    v.controls.target.copy(source.controls.target);
    v.controls.update();
  }
  syncing = false;
  renderAll();
}

// where the camera looks from (the subject's frame: X to the left, Y cranial, Z anterior)
const SIDES = { back: [0, 0, -1], front: [0, 0, 1], left: [1, 0, 0], right: [-1, 0, 0] };

function frameAll(side = 'back') {
  // one framing for every view (the union of their models), from one side of the subject
  const box = new THREE.Box3();
  for (const v of views) box.expandByObject(v.model);
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3());
  for (const v of views) {
    const dist = 0.62 * Math.max(size.y, size.x) / Math.tan(THREE.MathUtils.degToRad(v.camera.fov / 2));
    v.camera.near = dist / 100;
    v.camera.far = dist * 10;
    const [dx, dy, dz] = SIDES[side];
    v.camera.position.set(centre.x + dist * dx, centre.y + dist * dy, centre.z + dist * dz);
    v.camera.up.set(0, 1, 0);
    v.camera.zoom = 1;
    v.camera.updateProjectionMatrix();
    v.controls.target.copy(centre);
    v.controls.update();
  }
  renderAll();
}

function resize() {
  for (const v of views) {
    const w = v.canvas.clientWidth, h = v.canvas.clientHeight;
    if (w === 0 || h === 0) continue;
    v.renderer.setSize(w, h, false);
    v.camera.aspect = w / h;
    v.camera.updateProjectionMatrix();
  }
  renderAll();
}

function applyControls() {
  for (const box of root.querySelectorAll('input[data-part]')) {
    for (const v of views) {
      for (const m of v.parts[box.dataset.part] || []) m.visible = box.checked;
    }
  }
  const opacity = Number(root.querySelector('input[name="skin-opacity"]').value);
  for (const v of views) for (const m of v.parts.skin || []) m.material.opacity = opacity;
  renderAll();
}

async function load(block, panel) {
  const canvas = panel.querySelector('canvas');
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    fail(panel, 'this browser cannot draw WebGL (' + err.message + ')');
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0xffffff, 1);
  let gltf;
  try {
    gltf = await new GLTFLoader().parseAsync(base64Bytes(block.textContent), '');
  } catch (err) {
    fail(panel, 'the model of ' + block.dataset.label + ' cannot be read (' + (err && err.message || err) + ')');
    renderer.dispose();
    return;
  }
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 100);
  camera.add(new THREE.DirectionalLight(0xffffff, 2.2));
  scene.add(camera, new THREE.HemisphereLight(0xffffff, 0x667788, 1.2));
  const parts = {};
  gltf.scene.traverse((obj) => {
    if (!obj.isMesh) return;
    const part = partOf(obj);
    if (part === null) return;
    obj.geometry.computeVertexNormals();
    obj.material = MATERIALS[part]();
    obj.renderOrder = ORDER[part];
    (parts[part] = parts[part] || []).push(obj);
  });
  const expected = (block.dataset.parts || '').split(',').filter((s) => s);
  const missing = expected.filter((p) => !parts[p]);
  if (missing.length) {
    fail(panel, 'the model of ' + block.dataset.label + ' lacks its ' + missing.join(', '));
    renderer.dispose();
    return;
  }
  scene.add(gltf.scene);
  const controls = new OrbitControls(camera, canvas);
  const view = { canvas, renderer, scene, camera, controls, parts, model: gltf.scene };
  controls.addEventListener('change', () => follow(view));
  views.push(view);
  panel.dataset.state = 'ready';
  state.ready += 1;
}

async function main() {
  if (!root) return;
  const panels = Array.from(root.querySelectorAll('.view3d-panel'));
  await Promise.all(blocks.map((b, i) => load(b, panels[i])));
  resize();
  frameAll();
  applyControls();
  root.querySelectorAll('input').forEach((el) => el.addEventListener('input', applyControls));
  root.querySelectorAll('button[data-side]').forEach((b) => b.addEventListener('click', () => frameAll(b.dataset.side)));
  new ResizeObserver(resize).observe(root);
  state.done = true;
  root.dataset.state = state.failed ? 'error' : 'ready';
}

main().catch((err) => {
  state.errors.push(String(err));
  console.error('exutorso 3D view: ' + (err && err.stack || err));
  state.done = true;
});
