// The 3-D view of report.html: the cloud as coloured points, a turntable's mesh (where the job made
// one), the planes as translucent polygons with outlines, orbit/zoom/pan (OrbitControls), a height cut, hover and click for a plane's figures.
// Data: the JSON in <script id="report-data"> (written by lvlgpu.report.page). Sets
// window.lvlgpuReport = {ready, points, planes, error, screenOf} once the first frame is drawn.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

// a narrow field of view from afar: close to preview.png's orthographic look, little distortion
const FOV_DEG = 30;
const state = (window.lvlgpuReport = { ready: false, points: 0, planes: 0, meshTriangles: 0, error: null });
const data = JSON.parse(document.getElementById("report-data").textContent);

function bytes(b64) {
  const s = atob(b64);
  const out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out.buffer;
}

function fmt(x, digits) {
  return Number(x).toFixed(digits);
}

// The page's figures are sRGB values as they are in the files: no colour management, so a point's
// colour on screen is the colour in cloud.ply.
THREE.ColorManagement.enabled = false;

function pointCloud(cloud, clip) {
  const geom = new THREE.BufferGeometry();
  // positions quantised to uint16 over the cloud's box: the object's scale and position undo it
  const q = new Uint16Array(bytes(cloud.positions_u16));
  geom.setAttribute("position", new THREE.BufferAttribute(q, 3, true));
  geom.setAttribute("color", new THREE.BufferAttribute(new Uint8Array(bytes(cloud.colors_u8)), 3, true));
  const mat = new THREE.PointsMaterial({ size: 3, sizeAttenuation: false, vertexColors: true,
                                         clippingPlanes: [clip] });
  const pts = new THREE.Points(geom, mat);
  pts.scale.fromArray(cloud.scale);
  pts.position.fromArray(cloud.offset);
  pts.frustumCulled = false;
  return pts;
}

function planeObjects(plane, clip) {
  const group = new THREE.Group();
  const color = new THREE.Color(plane.color[0] / 255, plane.color[1] / 255, plane.color[2] / 255);
  if (plane.vertices_f32) {
    const geom = new THREE.BufferGeometry();
    geom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(bytes(plane.vertices_f32)), 3));
    geom.setIndex(new THREE.BufferAttribute(new Uint32Array(bytes(plane.triangles_u32)), 1));
    const mat = new THREE.MeshBasicMaterial({ color, transparent: true, opacity: 0.45,
                                              side: THREE.DoubleSide, depthWrite: false,
                                              clippingPlanes: [clip] });
    const mesh = new THREE.Mesh(geom, mat);
    mesh.userData.plane = plane;
    group.add(mesh);
  }
  // outlines are not cut, so a plane above the cut (the ceiling) is still seen as its outline
  const lineMat = new THREE.LineBasicMaterial({ color: color.clone().multiplyScalar(0.6) });
  for (const ring of plane.rings) {
    const geom = new THREE.BufferGeometry();
    geom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(ring), 3));
    group.add(new THREE.LineLoop(geom, lineMat));
  }
  group.userData.plane = plane;
  return group;
}

// a turntable's closed meshes (lvlgpu mesh): vertex colours, lit from the camera and from above
function meshObject(mesh, clip) {
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(new Float32Array(bytes(mesh.vertices_f32)), 3));
  geom.setAttribute("color", new THREE.BufferAttribute(new Uint8Array(bytes(mesh.colors_u8)), 3, true));
  geom.setIndex(new THREE.BufferAttribute(new Uint32Array(bytes(mesh.triangles_u32)), 1));
  geom.computeVertexNormals();
  const mat = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide,
                                              clippingPlanes: [clip] });
  return new THREE.Mesh(geom, mat);
}

function planeText(p) {
  return `plane ${p.id}: ${fmt(p.area_m2, 2)} m² (${fmt(p.total_area_m2, 2)} m² with holes filled), ` +
         `${p.holes} hole${p.holes === 1 ? "" : "s"}`;
}

function main() {
  const box = document.getElementById("viewer");
  const tip = document.getElementById("tip");
  const info = document.getElementById("plane-info");
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  renderer.localClippingEnabled = true;
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0xf4f4f4);
  box.insertBefore(renderer.domElement, box.firstChild);

  const up = new THREE.Vector3().fromArray(data.view.up).normalize();
  const lo = new THREE.Vector3().fromArray(data.view.box_min);
  const hi = new THREE.Vector3().fromArray(data.view.box_max);
  const centre = lo.clone().add(hi).multiplyScalar(0.5);
  const radius = Math.max(lo.distanceTo(hi) / 2, 1e-3);
  const hLo = data.view.height_range[0], hHi = data.view.height_range[1];
  const clip = new THREE.Plane(up.clone().negate(), hHi);  // keeps points with up . p <= constant

  const scene = new THREE.Scene();
  let cloud = null;
  if (data.cloud && data.cloud.count > 0) {
    cloud = pointCloud(data.cloud, clip);
    scene.add(cloud);
    state.points = data.cloud.count;
  }
  let surface = null;
  if (data.mesh && data.mesh.triangles > 0) {
    surface = meshObject(data.mesh, clip);
    scene.add(surface);
    scene.add(new THREE.AmbientLight(0xffffff, 0.55));
    const sun = new THREE.DirectionalLight(0xffffff, 0.9);
    sun.position.copy(up).multiplyScalar(radius * 4).add(new THREE.Vector3(radius, radius, 0));
    scene.add(sun);
    state.meshTriangles = data.mesh.triangles;
  }
  const planeGroup = new THREE.Group();
  const meshes = [];
  const groups = new Map();
  for (const p of data.planes) {
    const g = planeObjects(p, clip);
    planeGroup.add(g);
    groups.set(p.id, g);
    g.traverse((o) => { if (o.isMesh) meshes.push(o); });
  }
  scene.add(planeGroup);
  state.planes = data.planes.length;

  const camera = new THREE.PerspectiveCamera(FOV_DEG, 1, radius / 100, radius * 100);
  camera.up.copy(up);
  const controls = new OrbitControls(camera, renderer.domElement);
  const render = () => renderer.render(scene, camera);

  function resetView() {
    // from above and to one side, as preview.png: azimuth -60 deg, elevation 50 deg about `up`
    const a = THREE.MathUtils.degToRad(-60), e = THREE.MathUtils.degToRad(50);
    // east: world x made perpendicular to up (world y where x is up); north completes the frame
    const x = Math.abs(up.x) < 0.9 ? new THREE.Vector3(1, 0, 0) : new THREE.Vector3(0, 1, 0);
    const east = x.sub(up.clone().multiplyScalar(x.dot(up))).normalize();
    const north = new THREE.Vector3().crossVectors(up, east);
    const dir = east.multiplyScalar(Math.cos(e) * Math.cos(a))
      .add(north.multiplyScalar(Math.cos(e) * Math.sin(a))).add(up.clone().multiplyScalar(Math.sin(e)));
    camera.position.copy(centre).add(dir.multiplyScalar(radius / Math.tan(THREE.MathUtils.degToRad(FOV_DEG / 2))));
    controls.target.copy(centre);
    controls.update();
    render();
  }

  function resize() {
    const w = Math.max(box.clientWidth, 100), h = Math.max(box.clientHeight, 100);
    renderer.setSize(w, h, true);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    render();
  }

  controls.addEventListener("change", render);
  window.addEventListener("resize", resize);

  const cut = document.getElementById("cut");
  const cutLabel = document.getElementById("cut-label");
  function applyCut() {
    const f = Number(cut.value) / 100;
    clip.constant = hLo + f * (hHi - hLo) + (f >= 1 ? radius : 0);
    cutLabel.textContent = f >= 1 ? "none" : `${cut.value} % of the height`;
    render();
  }
  cut.addEventListener("input", applyCut);
  document.getElementById("show-planes").addEventListener("change", (ev) => {
    planeGroup.visible = ev.target.checked;
    render();
  });
  const showMesh = document.getElementById("show-mesh");
  if (showMesh) showMesh.addEventListener("change", (ev) => {
    if (surface) surface.visible = ev.target.checked;
    render();
  });
  document.getElementById("show-cloud").addEventListener("change", (ev) => {
    if (cloud) cloud.visible = ev.target.checked;
    render();
  });
  const size = document.getElementById("point-size");
  size.addEventListener("input", () => {
    if (cloud) cloud.material.size = Number(size.value);
    render();
  });
  document.getElementById("reset-view").addEventListener("click", resetView);
  for (const box of document.querySelectorAll("input.plane-toggle")) {
    box.addEventListener("change", () => {
      const g = groups.get(Number(box.dataset.plane));
      if (g) g.visible = box.checked;
      render();
    });
  }

  // hover: the nearest visible plane polygon under the pointer; click: keep it and mark its row
  const ray = new THREE.Raycaster();
  const pointer = new THREE.Vector2();
  function planeAt(ev) {
    const r = renderer.domElement.getBoundingClientRect();
    pointer.set(((ev.clientX - r.left) / r.width) * 2 - 1, -((ev.clientY - r.top) / r.height) * 2 + 1);
    ray.setFromCamera(pointer, camera);
    const visible = meshes.filter((m) => planeGroup.visible && m.parent.visible);
    for (const hit of ray.intersectObjects(visible, false)) {
      if (up.dot(hit.point) <= clip.constant) return hit.object.userData.plane;  // not cut away
    }
    return null;
  }
  renderer.domElement.addEventListener("pointermove", (ev) => {
    const p = planeAt(ev);
    if (!p) { tip.hidden = true; return; }
    tip.textContent = planeText(p);
    tip.style.left = `${ev.offsetX + 14}px`;
    tip.style.top = `${ev.offsetY + 14}px`;
    tip.hidden = false;
  });
  renderer.domElement.addEventListener("pointerleave", () => { tip.hidden = true; });
  renderer.domElement.addEventListener("click", (ev) => {
    const p = planeAt(ev);
    for (const row of document.querySelectorAll("tr.plane-row")) {
      row.classList.toggle("picked", p !== null && Number(row.dataset.plane) === p.id);
    }
    info.textContent = p ? planeText(p) : "click a plane polygon for its figures";
  });

  // for tests and the console: where a point (page coordinates, relative to data.origin) is drawn
  state.screenOf = (xyz) => {
    const v = new THREE.Vector3().fromArray(xyz).project(camera);
    const r = renderer.domElement.getBoundingClientRect();
    return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
  };

  cut.value = String(Math.round(data.view.default_cut * 100));
  resize();
  applyCut();
  resetView();
  state.ready = true;
  document.body.dataset.view = "ready";
}

try {
  main();
} catch (err) {
  state.error = String(err && err.message ? err.message : err);
  document.body.dataset.view = "failed";
  const box = document.getElementById("viewer");
  box.textContent = `The 3-D view cannot be shown here (${state.error}). WebGL 2 is needed.`;
  box.classList.add("no-webgl");
  console.warn("lvlgpu report: 3-D view unavailable:", state.error);
}
