// dtpipe's twin viewer: the GLB embedded in the report page (base64 in <script id="twin-glb">),
// shown with three.js (orbit, zoom, click an object for what its GLB extras say). Bundled by
// scripts/setup.sh (esbuild) into viewer.min.js, which `dtpipe report` inlines into the page.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const state = { ready: false, error: null, objects: [], selected: null };
window.dtpipeViewer = state;

function fallback(why) {
  state.error = why;
  document.getElementById('twin-view').hidden = true;
  document.getElementById('twin-static').hidden = false;
  document.getElementById('twin-note').textContent = `Interactive view unavailable (${why}); a static picture instead.`;
}

const metres = v => v.map(x => x.toFixed(2)).join(', ');

function describe(info) {
  const cls = info.class_score === undefined ? info.class : `${info.class} (${Math.round(info.class_score * 100)} %)`;
  const rows = [['name', info.name], ['kind', info.kind], ['role', info.role], ['class', cls]];
  const b = info.bbox;
  if (b && b.center && b.size) {
    rows.push(['centre (m)', metres(b.center)]);
    rows.push(['size (m)', b.size.map(x => x.toFixed(2)).join(' × ')]);
    if (b.yaw_deg !== undefined) rows.push(['yaw', `${b.yaw_deg.toFixed(1)}°`]);
  }
  const c = info.completion;
  if (c) {
    const chosen = c.method ?? '-';
    const score = c.scores && c.scores[chosen] ? c.scores[chosen].score : undefined;
    rows.push(['completion', score === undefined ? chosen : `${chosen} (score ${score.toFixed(3)})`]);
    if (c.observed !== undefined) rows.push(['points', `${c.observed.toLocaleString('en')} observed, ${(c.added ?? 0).toLocaleString('en')} added`]);
  }
  return rows.filter(([, v]) => v !== undefined && v !== null)
    .map(([k, v]) => `<tr><th>${k}</th><td>${String(v).replace(/&/g, '&amp;').replace(/</g, '&lt;')}</td></tr>`).join('');
}

function main() {
  const holder = document.getElementById('twin-view');
  const data = document.getElementById('twin-glb');
  if (!holder || !data) return;
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    fallback('no WebGL');
    return;
  }
  const width = holder.clientWidth || 900, height = 560;
  renderer.setSize(width, height);
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  holder.prepend(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0xf2f2f0);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x888880, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.6);
  sun.position.set(5, 12, 8);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(45, width / height, 0.05, 5000);
  const controls = new OrbitControls(camera, renderer.domElement);
  const raw = Uint8Array.from(atob(data.textContent.trim()), ch => ch.charCodeAt(0));
  new GLTFLoader().parse(raw.buffer, '', gltf => {
    scene.add(gltf.scene);
    gltf.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(gltf.scene);
    const centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3()).length();
    camera.position.copy(centre).add(new THREE.Vector3(0.35, 0.8, 0.6).multiplyScalar(size));
    camera.near = size / 1000; camera.far = size * 20; camera.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();
    const meshes = [];
    gltf.scene.traverse(o => { if (o.isMesh) meshes.push(o); });
    const list = document.getElementById('twin-objects');
    const info = document.getElementById('twin-selected');
    const select = mesh => {
      if (state.selected) state.selected.material.color.copy(state.selected.userData.dtpipeColour);
      state.selected = mesh;
      mesh.material.color.setHex(0xff9d00);  // the selected object in amber, as in the list
      info.innerHTML = describe(mesh.userData);
      for (const li of list.children) li.classList.toggle('on', li.dataset.name === mesh.name);
      if (state.render) state.render();
    };
    for (const m of meshes) {
      m.material = m.material.clone();  // its own, so that highlighting one does not light others
      m.userData.dtpipeColour = m.material.color.clone();
      // walls and ceilings from their inside only: a look into the room, not at its outside
      if (m.userData.role === 'wall' || m.userData.role === 'ceiling') m.material.side = THREE.FrontSide;
      const li = document.createElement('li');
      li.dataset.name = m.name;
      li.textContent = m.name + (m.userData.role ? ` (${m.userData.role})` : '');
      li.addEventListener('click', () => select(m));
      list.appendChild(li);
    }
    const ray = new THREE.Raycaster(), at = new THREE.Vector2();
    let down = null;
    renderer.domElement.addEventListener('pointerdown', e => { down = [e.clientX, e.clientY]; });
    renderer.domElement.addEventListener('pointerup', e => {
      if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;  // a drag orbits
      const r = renderer.domElement.getBoundingClientRect();
      at.set(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1);
      ray.setFromCamera(at, camera);
      const hit = ray.intersectObjects(meshes, false)[0];
      if (hit) select(hit.object);
    });
    state.objects = meshes.map(m => m.name);
    state.selectedName = () => (state.selected ? state.selected.name : null);
    // Where on the page a click lands on `name` (the middle of its largest triangle facing the
    // camera), and whether that spot shows it (nothing in front): for tests and tours.
    state.aim = name => {
      const m = meshes.find(x => x.name === name);
      const pos = m.geometry.getAttribute('position'), index = m.geometry.getIndex();
      const tri = new THREE.Triangle(), a = new THREE.Vector3(), b = new THREE.Vector3(), c = new THREE.Vector3();
      let best = -1, where = null;
      for (let f = 0; f < index.count; f += 3) {
        a.fromBufferAttribute(pos, index.getX(f)).applyMatrix4(m.matrixWorld);
        b.fromBufferAttribute(pos, index.getX(f + 1)).applyMatrix4(m.matrixWorld);
        c.fromBufferAttribute(pos, index.getX(f + 2)).applyMatrix4(m.matrixWorld);
        tri.set(a, b, c);
        const mid = tri.getMidpoint(new THREE.Vector3());
        const facing = -tri.getNormal(new THREE.Vector3()).dot(mid.clone().sub(camera.position).normalize());
        const score = tri.getArea() * Math.abs(facing);
        if (score > best) { best = score; where = mid; }
      }
      const ndc = where.clone().project(camera);
      ray.setFromCamera(new THREE.Vector2(ndc.x, ndc.y), camera);
      const hit = ray.intersectObjects(meshes, false)[0];
      const r = renderer.domElement.getBoundingClientRect();
      return { x: r.left + (ndc.x + 1) / 2 * r.width, y: r.top + (1 - ndc.y) / 2 * r.height,
               visible: Math.abs(ndc.x) < 1 && Math.abs(ndc.y) < 1 && !!hit && hit.object === m };
    };
    // drawn when something changes (orbit, zoom, a selection), not every frame: an idle page costs nothing
    const render = () => renderer.render(scene, camera);
    controls.addEventListener('change', render);
    state.render = render;
    render();
    state.ready = true;
  }, err => fallback(String(err)));
}

main();
