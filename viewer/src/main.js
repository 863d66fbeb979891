// The viewer of one released sequence: the SMPL mesh skinned in the page from the per-frame pose
// parameters (three.js SkinnedMesh: linear blend skinning of the shaped template, 4 weights per
// vertex), the floor, the root trajectory, the phone's camera path and frustum, the RGB frame and
// per-frame plots. Everything comes from the JSON payload in <script id="emdb-data">, written by
// emdb_core/release/viewer.py; nothing is loaded from outside the page.
//
// World frame: the release's (ARKit's world, y up, metres), which is three.js's convention too.
// Cameras: T_cam_world in OpenCV's convention (x right, y down, z forward).

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

function bytes(b64) {
  const s = atob(b64);
  const out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out;
}

function array(field) {
  const types = { f4: Float32Array, u2: Uint16Array, u1: Uint8Array, u4: Uint32Array };
  const raw = bytes(field.data);
  return new types[field.dtype](raw.buffer, raw.byteOffset, raw.byteLength / types[field.dtype].BYTES_PER_ELEMENT);
}

// A posable body: a SkinnedMesh bound to the 24 joints of its shaped rest pose.
function makeBody(model, colour) {
  const vRest = array(model.v_rest);
  const joints = array(model.joints_rest);
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(vRest, 3));
  geometry.setIndex(new THREE.BufferAttribute(array(model.faces), 1));
  geometry.setAttribute("skinIndex", new THREE.BufferAttribute(array(model.skin_index), 4));
  geometry.setAttribute("skinWeight", new THREE.BufferAttribute(array(model.skin_weight), 4));
  geometry.computeVertexNormals();
  const bones = [];
  for (let k = 0; k < model.parents.length; k++) {
    const bone = new THREE.Bone();
    const p = model.parents[k];
    const at = new THREE.Vector3(joints[3 * k], joints[3 * k + 1], joints[3 * k + 2]);
    if (p >= 0) {
      at.sub(new THREE.Vector3(joints[3 * p], joints[3 * p + 1], joints[3 * p + 2]));
      bones[p].add(bone);
    }
    bone.position.copy(at);
    bones.push(bone);
  }
  const material = new THREE.MeshLambertMaterial({ color: colour, side: THREE.DoubleSide });
  const mesh = new THREE.SkinnedMesh(geometry, material);
  mesh.add(bones[0]);
  mesh.bind(new THREE.Skeleton(bones));
  mesh.frustumCulled = false; // the bounding box is the rest pose's, not the posed body's
  return { mesh, bones, root: new THREE.Vector3(joints[0], joints[1], joints[2]) };
}

const axis = new THREE.Vector3();
function setAxisAngle(q, x, y, z) {
  const angle = Math.hypot(x, y, z);
  if (angle < 1e-12) q.identity();
  else q.setFromAxisAngle(axis.set(x / angle, y / angle, z / angle), angle);
}

function poseBody(body, poses, trans, frame) {
  const p = frame * 72;
  body.bones.forEach((bone, k) => setAxisAngle(bone.quaternion, poses[p + 3 * k], poses[p + 3 * k + 1], poses[p + 3 * k + 2]));
  body.bones[0].position.set(body.root.x + trans[3 * frame], body.root.y + trans[3 * frame + 1], body.root.z + trans[3 * frame + 2]);
}

// The phone's centre and the corners of its image at depth d, in the world: [apex, c0..c3].
function frustumWorld(T, frame, K, width, height, d) {
  const o = 16 * frame;
  const R = (i, j) => T[o + 4 * i + j];
  const t = [T[o + 3], T[o + 7], T[o + 11]];
  const toWorld = (c) => [0, 1, 2].map((j) => R(0, j) * (c[0] - t[0]) + R(1, j) * (c[1] - t[1]) + R(2, j) * (c[2] - t[2]));
  const corners = [[0, 0], [width, 0], [width, height], [0, height]].map(([u, v]) => toWorld([
    ((u - K[2]) / K[0]) * d, ((v - K[5]) / K[4]) * d, d]));
  return [toWorld([0, 0, 0]), ...corners];
}

function line(points, colour) {
  const geometry = new THREE.BufferGeometry().setFromPoints(points.map((p) => new THREE.Vector3(...p)));
  return new THREE.Line(geometry, new THREE.LineBasicMaterial({ color: colour }));
}

// The plots (every frame's values, the good-frames mask) drawn once per canvas size into an
// offscreen canvas; each shown frame copies it and adds the cursor.
function plotter(canvas, data) {
  const still = document.createElement("canvas");
  function drawStill(w, h) {
    still.width = w;
    still.height = h;
    const ctx = still.getContext("2d");
    const n = data.n_frames;
    const x = (i) => (i / Math.max(n - 1, 1)) * (w - 1);
    ctx.fillStyle = "rgba(120,120,120,0.25)"; // frames outside the good-frames mask
    data.goodMask.forEach((g, i) => { if (!g) ctx.fillRect(x(i) - w / n / 2, 0, Math.max(w / n, 1), h); });
    const rows = data.plots.length;
    data.plots.forEach((plot, r) => {
      const values = plot.valuesArray;
      const top = (r * h) / rows, height = h / rows;
      let max = 0;
      values.forEach((v) => { if (Number.isFinite(v)) max = Math.max(max, v); });
      ctx.strokeStyle = plot.colour;
      ctx.lineWidth = devicePixelRatio;
      ctx.beginPath();
      let pen = false;
      values.forEach((v, i) => {
        if (!Number.isFinite(v)) { pen = false; return; }
        const y = top + height - 4 - (v / (max || 1)) * (height - 16);
        if (pen) ctx.lineTo(x(i), y); else ctx.moveTo(x(i), y);
        pen = true;
      });
      ctx.stroke();
      ctx.fillStyle = "#ddd";
      ctx.font = `${11 * devicePixelRatio}px sans-serif`;
      ctx.fillText(`${plot.label} (max ${max.toFixed(1)} ${plot.unit})`, 4, top + 12 * devicePixelRatio);
    });
  }
  return (frame) => {
    const w = Math.round(canvas.clientWidth * devicePixelRatio), h = Math.round(canvas.clientHeight * devicePixelRatio);
    if (canvas.width !== w || canvas.height !== h || still.width !== w || still.height !== h) {
      canvas.width = w;
      canvas.height = h;
      drawStill(w, h);
    }
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, w, h);
    ctx.drawImage(still, 0, 0);
    const x = (frame / Math.max(data.n_frames - 1, 1)) * (w - 1);
    ctx.strokeStyle = "#fff";
    ctx.beginPath();
    ctx.moveTo(x, 0);
    ctx.lineTo(x, h);
    ctx.stroke();
  };
}

function main() {
  const data = JSON.parse(document.getElementById("emdb-data").textContent);
  const n = data.n_frames;
  data.goodMask = array(data.good);
  data.plots.forEach((p) => { p.valuesArray = array(p.values); });
  const view = document.getElementById("view");
  // no multisampling: where WebGL is drawn in software (no GPU, as in headless Chromium here) it costs
  // 2-3x the frame time (benchmarks/results/viewer.md)
  const renderer = new THREE.WebGLRenderer({ antialias: false });
  renderer.setPixelRatio(devicePixelRatio);
  view.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(data.background);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(2, 4, 3);
  scene.add(sun);

  const bodies = data.bodies.map((b) => {
    const body = makeBody(data.models[b.model], b.colour);
    scene.add(body.mesh);
    return { ...body, poses: array(b.poses), trans: array(b.trans), label: b.label, key: b.key };
  });
  const floor = new THREE.GridHelper(data.floor.size, data.floor.size * 2, 0x888888, 0x555555);
  floor.position.set(data.floor.centre[0], data.floor.y, data.floor.centre[1]);
  scene.add(floor);
  const roots = array(data.root_path);
  const rootPoints = Array.from({ length: n }, (_, i) => [roots[3 * i], roots[3 * i + 1], roots[3 * i + 2]]);
  const trajectory = line(rootPoints, 0xffcc33);
  const marker = new THREE.Mesh(new THREE.SphereGeometry(0.04, 16, 8), new THREE.MeshBasicMaterial({ color: 0xffcc33 }));
  scene.add(trajectory, marker);
  const T = array(data.camera.T_cam_world);
  const K = data.camera.K;
  const centres = Array.from({ length: n }, (_, i) => frustumWorld(T, i, K, data.camera.width, data.camera.height, 0)[0]);
  const cameraPath = line(centres, 0x66ccff);
  const frustumGeometry = new THREE.BufferGeometry();
  frustumGeometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(16 * 3), 3));
  const frustum = new THREE.LineSegments(frustumGeometry, new THREE.LineBasicMaterial({ color: 0x66ccff }));
  scene.add(cameraPath, frustum);

  const camera = new THREE.PerspectiveCamera(50, 1, 0.01, 200);
  const centre = new THREE.Vector3(data.floor.centre[0], data.floor.y + 0.9, data.floor.centre[1]);
  camera.position.set(centre.x + 3.5, centre.y + 2.0, centre.z + 3.5);
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  controls.update();

  const image = document.getElementById("rgb");
  const slider = document.getElementById("frame");
  const label = document.getElementById("frame-label");
  const drawPlots = plotter(document.getElementById("plots"), data);
  const play = document.getElementById("play");
  slider.max = String(n - 1);
  const state = { frame: 0, nFrames: n, playing: false, ready: false, framesShown: 0, frustum: null,
                  visible: {}, pixelRatio: devicePixelRatio };
  window.viewerState = state;

  function show(frame) {
    state.frame = Math.max(0, Math.min(n - 1, frame | 0));
    bodies.forEach((b) => poseBody(b, b.poses, b.trans, state.frame));
    marker.position.set(...rootPoints[state.frame]);
    const f = frustumWorld(T, state.frame, K, data.camera.width, data.camera.height, data.camera.frustum_depth_m);
    const segments = [0, 1, 0, 2, 0, 3, 0, 4, 1, 2, 2, 3, 3, 4, 4, 1].flatMap((i) => f[i]);
    frustumGeometry.attributes.position.array.set(segments);
    frustumGeometry.attributes.position.needsUpdate = true;
    frustumGeometry.computeBoundingSphere();
    state.frustum = f;
    if (data.images) image.src = "data:image/jpeg;base64," + data.images[state.frame];
    slider.value = String(state.frame);
    label.textContent = `frame ${state.frame + 1} / ${n}${data.goodMask[state.frame] ? "" : " (not a good frame)"}`;
    drawPlots(state.frame);
  }

  const toggles = {
    g: ["ground truth", bodies.filter((b) => b.key === "g").map((b) => b.mesh)],
    t: ["root trajectory", [trajectory, marker]],
    c: ["camera path", [cameraPath, frustum]],
    f: ["floor", [floor]],
    i: ["RGB panel", [], () => document.getElementById("side").classList.toggle("hidden")],
  };
  function toggle(key) {
    const [name, objects, extra] = toggles[key];
    objects.forEach((o) => { o.visible = !o.visible; });
    if (extra) extra();
    state.visible[name] = objects.length ? objects[0].visible : !document.getElementById("side").classList.contains("hidden");
  }
  Object.entries(toggles).forEach(([key, [name, objects]]) => {
    if (key !== "i" && !objects.length) return;
    const button = document.createElement("button");
    button.textContent = `${name} [${key}]`;
    button.onclick = () => toggle(key);
    document.getElementById("toggles").appendChild(button);
    state.visible[name] = true;
  });

  let last = performance.now(), carry = 0;
  function setPlaying(on) {
    state.playing = on;
    if (!on && state.pixelRatio !== devicePixelRatio) { // a still at full resolution
      state.pixelRatio = devicePixelRatio;
      renderer.setPixelRatio(devicePixelRatio);
    }
    play.textContent = on ? "pause [space]" : "play [space]";
    last = performance.now();
    carry = 0;
  }
  play.onclick = () => setPlaying(!state.playing);
  slider.oninput = () => { setPlaying(false); show(Number(slider.value)); };
  window.addEventListener("keydown", (e) => {
    if (e.key === " ") { e.preventDefault(); setPlaying(!state.playing); }
    else if (e.key === "ArrowRight") show(state.frame + 1);
    else if (e.key === "ArrowLeft") show(state.frame - 1);
    else if (toggles[e.key]) toggle(e.key);
  });
  window.viewerShow = show; // for scripted use (the tests scrub through it as the slider does)
  // body b's vertex i as the page skins it at the current frame, world [m]
  state.vertex = (b, i) => {
    scene.updateMatrixWorld(true);
    return bodies[b].mesh.getVertexPosition(i, new THREE.Vector3()).toArray();
  };

  function resize() {
    const w = view.clientWidth, h = view.clientHeight;
    renderer.setSize(w, h);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
    drawPlots(state.frame);
  }
  window.addEventListener("resize", resize);
  resize();
  show(0);

  // While playing, the drawing resolution follows the frame time: where WebGL is drawn in software
  // (no GPU) a full-resolution frame can take longer than the capture's frame interval, so the
  // resolution drops (to half at most) until frames are drawn at the capture's rate, and comes
  // back when there is time to spare.
  const budget = 1000 / data.fps;
  const intervals = [];
  function adapt(interval) {
    intervals.push(interval);
    if (intervals.length < 15) return;
    const mean = intervals.reduce((a, b) => a + b) / intervals.length;
    intervals.length = 0;
    const ratio = mean > 1.1 * budget ? Math.max(0.5 * devicePixelRatio, state.pixelRatio * 0.8)
      : mean < 0.6 * budget ? Math.min(devicePixelRatio, state.pixelRatio / 0.8) : state.pixelRatio;
    if (ratio !== state.pixelRatio) {
      state.pixelRatio = ratio;
      renderer.setPixelRatio(ratio);
    }
  }

  renderer.setAnimationLoop((now) => {
    if (state.playing) { // frames at the capture's rate, whatever the display's
      carry += ((now - last) / 1000) * data.fps;
      const step = Math.floor(carry);
      carry -= step;
      if (step) show((state.frame + step) % n);
      adapt(now - last);
    }
    last = now;
    controls.update();
    renderer.render(scene, camera);
    state.framesShown++;
    state.ready = true;
  });
}

main();
