// A web viewer's view of a GLB: three.js's GLTFLoader loads it, and each object is clicked: a ray
// through the middle of a camera 5 cm in front of the object's largest triangle, looking at it.
// node three_click.mjs NODE_MODULES/three TWIN.glb  ->  {meshes: [{name, userData, color, ...}], clicks: [{aimed, hit, userData}]}
const [three, glbPath] = process.argv.slice(2);
const THREE = await import(`${three}/build/three.module.js`);
const { GLTFLoader } = await import(`${three}/examples/jsm/loaders/GLTFLoader.js`);
const fs = await import('node:fs');
const data = fs.readFileSync(glbPath);
const gltf = await new GLTFLoader().parseAsync(data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength), '');
gltf.scene.updateMatrixWorld(true);
const meshes = [];
gltf.scene.traverse(o => { if (o.isMesh) meshes.push(o); });
const camera = new THREE.PerspectiveCamera(50, 1, 0.001, 1000);
const raycaster = new THREE.Raycaster();
const out = { meshes: [], clicks: [] };
for (const m of meshes) {
  out.meshes.push({ name: m.name, userData: m.userData, color: m.material.color.getHexString(),
                    vertexColors: m.material.vertexColors, material: m.material.type });
  const pos = m.geometry.getAttribute('position'), index = m.geometry.getIndex();
  const tri = new THREE.Triangle(), a = new THREE.Vector3(), b = new THREE.Vector3(), c = new THREE.Vector3();
  let best = -1, where = null, normal = null;
  for (let f = 0; f < index.count; f += 3) {
    a.fromBufferAttribute(pos, index.getX(f)).applyMatrix4(m.matrixWorld);
    b.fromBufferAttribute(pos, index.getX(f + 1)).applyMatrix4(m.matrixWorld);
    c.fromBufferAttribute(pos, index.getX(f + 2)).applyMatrix4(m.matrixWorld);
    tri.set(a, b, c);
    const area = tri.getArea();
    if (area > best) { best = area; where = tri.getMidpoint(new THREE.Vector3()); normal = tri.getNormal(new THREE.Vector3()); }
  }
  camera.position.copy(where).addScaledVector(normal, 0.05);
  camera.lookAt(where);
  camera.updateMatrixWorld(true);
  raycaster.setFromCamera(new THREE.Vector2(0, 0), camera);
  const hit = raycaster.intersectObjects(gltf.scene.children, true)[0];
  out.clicks.push({ aimed: m.name, hit: hit ? hit.object.name : null, userData: hit ? hit.object.userData : null });
}
console.log(JSON.stringify(out));
