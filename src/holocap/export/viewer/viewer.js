// holocap viewer: plays a capture's skinned, animated mesh (capture.glb) with its camera frusta
// and its input videos kept in sync. Reads viewer.json (written by `holocap export -f viewer`).
//
// Time: frame i is shown at animation time times[i] (seconds from 0); camera c's video shows it at
// timestamps[i] - time_offset[c] (the capture's clock is the reference camera's; a camera's offset
// is what is added to its frame times to reach that clock, docs/CAMERAS.md).
//
// For tests and scripts: window.holocapViewer (ready, error, frameCount, frame, setFrame(i),
// play(), pause(), boneNames(), boneWorldPosition(name), morphWeights(), videoTimes(),
// expectedVideoTimes(i), pixelStats()). Failures are logged with console.error.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const BACKGROUND = 0x20242a;
const SEEK_EPSILON = 1e-3; // s past a frame's time, so that a seek lands inside that frame
const MAX_DRIFT = 0.1; // s a playing video may drift from the animation clock before it is re-seeked
const WAIT_MS = 10000; // longest wait for a video's metadata or a seek
const PALETTE = [0xe6194b, 0x3cb44b, 0xffe119, 0x4363d8, 0xf58231, 0x911eb4, 0x46f0f0, 0xf032e6];

const api = {
  ready: false, error: null, frameCount: 0, frame: 0, playing: false, cameras: [], videos: {},
};
window.holocapViewer = api;

const $ = (id) => document.getElementById(id);

function setStatus(text, isError = false) {
  const element = $('status');
  element.textContent = text;
  element.classList.toggle('error', isError);
}

function fail(error) {
  api.error = String((error && error.message) || error);
  console.error('holocap viewer:', error);
  setStatus(`error: ${api.error}`, true);
}

function withTimeout(promise, ms) {
  return Promise.race([promise, new Promise((resolve) => setTimeout(resolve, ms))]);
}

function once(target, events) {
  return new Promise((resolve) => {
    const done = (event) => {
      for (const name of events) target.removeEventListener(name, done);
      resolve(event.type);
    };
    for (const name of events) target.addEventListener(name, done);
  });
}

// A camera's centre and its image corners at `depth` metres, in world coordinates.
function frustumPoints(camera, depth) {
  const R = new THREE.Matrix3().set(...camera.R.flat()); // world -> camera, row-major
  const Rt = R.clone().transpose();
  const t = new THREE.Vector3(...camera.t);
  const toWorld = (p) => p.sub(t).applyMatrix3(Rt);
  const centre = toWorld(new THREE.Vector3());
  const [[fx, , cx], [, fy, cy]] = camera.K;
  const [width, height] = camera.image_size;
  const corner = (u, v) => toWorld(new THREE.Vector3((u - cx) / fx * depth, (v - cy) / fy * depth, depth));
  const corners = [corner(-0.5, -0.5), corner(width - 0.5, -0.5), corner(width - 0.5, height - 0.5),
    corner(-0.5, height - 0.5)];
  const up = corner((width - 1) / 2, -0.5 - 0.25 * height); // the tip of the "this side up" triangle
  return { centre, corners, up };
}

function frustumObject(camera, depth, colour) {
  const { centre, corners, up } = frustumPoints(camera, depth);
  const segments = [];
  for (const c of corners) segments.push(centre, c);
  for (let k = 0; k < 4; k++) segments.push(corners[k], corners[(k + 1) % 4]);
  segments.push(corners[0], up, up, corners[1]);
  const geometry = new THREE.BufferGeometry().setFromPoints(segments);
  const group = new THREE.Group();
  group.name = `frustum ${camera.name}`;
  group.add(new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: colour })));
  group.add(labelSprite(camera.name, colour, centre, depth));
  return group;
}

function labelSprite(text, colour, position, size) {
  const canvas = document.createElement('canvas');
  canvas.width = 256;
  canvas.height = 64;
  const context = canvas.getContext('2d');
  context.font = 'bold 40px sans-serif';
  context.fillStyle = `#${new THREE.Color(colour).getHexString()}`;
  context.textBaseline = 'middle';
  context.fillText(text, 8, 32);
  const texture = new THREE.CanvasTexture(canvas);
  texture.colorSpace = THREE.SRGBColorSpace;
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: texture, depthTest: false, transparent: true }));
  sprite.scale.set(size * 2, size / 2, 1);
  sprite.position.copy(position).add(new THREE.Vector3(0, size * 0.6, 0));
  return sprite;
}

async function loadConfig() {
  const response = await fetch('viewer.json');
  if (!response.ok) throw new Error(`viewer.json: HTTP ${response.status}`);
  const config = await response.json();
  if (config.format !== 'holocap.viewer' || config.version !== 1) {
    throw new Error(`viewer.json: not a holocap.viewer v1 file (${config.format} v${config.version})`);
  }
  return config;
}

// The original glTF node names (GLTFLoader rewrites names such as "upperarm01.R").
function nodesByName(gltf) {
  const byName = new Map();
  gltf.scene.traverse((object) => {
    const association = gltf.parser.associations.get(object);
    if (association && association.nodes !== undefined) {
      byName.set(gltf.parser.json.nodes[association.nodes].name, object);
    }
  });
  return byName;
}

function videoStrip(config) {
  const strip = $('videos');
  const entries = [];
  config.cameras.forEach((camera, index) => {
    api.videos[camera.name] = camera.video;
    const figure = document.createElement('figure');
    figure.style.setProperty('--camera-colour', `#${new THREE.Color(PALETTE[index % PALETTE.length]).getHexString()}`);
    const caption = document.createElement('figcaption');
    caption.textContent = camera.video ? camera.name : `${camera.name}: no video`;
    if (camera.video) {
      const video = document.createElement('video');
      video.muted = true;
      video.playsInline = true;
      video.preload = 'auto';
      video.dataset.camera = camera.name;
      video.src = camera.video;
      video.addEventListener('error', () => {
        console.warn(`holocap viewer: ${camera.video} cannot be played here (${video.error && video.error.message})`);
        caption.textContent = `${camera.name}: video cannot be played in this browser`;
      });
      figure.append(video);
      entries.push({ camera, video, figure });
    }
    figure.append(caption);
    strip.append(figure);
  });
  if (config.missing_videos.length) {
    const note = document.createElement('p');
    note.className = 'note';
    note.textContent = `Input video not found for ${config.missing_videos.join(', ')}: the viewer plays the `
      + 'mesh without it (re-export with the videos in place, or with --inputs).';
    strip.append(note);
  }
  return entries;
}

async function main() {
  const config = await loadConfig();
  document.title = `holocap viewer — ${config.name}`;
  $('title').textContent = `holocap viewer — ${config.name}`;
  const { times, timestamps } = config;
  const frameCount = config.frames;
  api.cameras = config.cameras.map((camera) => camera.name);

  const stage = $('stage');
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setClearColor(BACKGROUND);
  stage.append(renderer.domElement);
  const scene = new THREE.Scene();
  const view = new THREE.PerspectiveCamera(45, 1, 0.01, 200);
  const controls = new OrbitControls(view, renderer.domElement);
  controls.enableDamping = false;
  scene.add(new THREE.HemisphereLight(0xffffff, 0x445566, 2.2));
  const sun = new THREE.DirectionalLight(0xffffff, 1.8);
  sun.position.set(2, 5, 3);
  scene.add(sun);
  const grid = new THREE.GridHelper(10, 20, 0x556070, 0x39404a); // the floor, y = 0
  scene.add(grid);

  const gltf = await new GLTFLoader().loadAsync(config.glb);
  scene.add(gltf.scene);
  let mesh = null;
  gltf.scene.traverse((object) => { if (object.isSkinnedMesh) mesh = object; });
  if (!mesh) throw new Error(`${config.glb}: no skinned mesh`);
  mesh.material = new THREE.MeshStandardMaterial({ color: 0xc9a27e, roughness: 0.75, metalness: 0.0 });
  mesh.frustumCulled = false; // its bounds are the bind pose's; the capture moves it
  const skeleton = new THREE.SkeletonHelper(gltf.scene);
  skeleton.visible = false;
  scene.add(skeleton);
  if (!gltf.animations.length) throw new Error(`${config.glb}: no animation`);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(gltf.animations[0]);
  action.play();
  const nodes = nodesByName(gltf);

  const sampleAnimation = (time) => {
    action.time = time; // sampled as is: an update of 0 s neither loops nor clamps
    mixer.update(0);
    gltf.scene.updateMatrixWorld(true);
  };
  sampleAnimation(times[0]);

  // Frusta, sized to the distance from each camera to the body.
  const body = new THREE.Box3();
  for (const name of config.bones) {
    const node = nodes.get(name);
    if (node) body.expandByPoint(node.getWorldPosition(new THREE.Vector3()));
  }
  const bodyCentre = body.getCenter(new THREE.Vector3());
  const everything = body.clone();
  config.cameras.forEach((camera, index) => {
    const { centre } = frustumPoints(camera, 1);
    const depth = Math.max(0.1, 0.12 * centre.distanceTo(bodyCentre));
    scene.add(frustumObject(camera, depth, PALETTE[index % PALETTE.length]));
    everything.expandByPoint(centre);
  });
  const radius = everything.getBoundingSphere(new THREE.Sphere()).radius;
  controls.target.copy(bodyCentre);
  const reach = Math.max(...[...config.cameras.map((c) => frustumPoints(c, 1).centre), body.min, body.max]
    .map((p) => p.distanceTo(bodyCentre)), 1.0);
  view.position.copy(bodyCentre).add(new THREE.Vector3(0.5, 0.55, 1).normalize().multiplyScalar(reach * 1.5));
  view.near = Math.max(0.01, reach / 500);
  view.far = reach * 20 + radius;
  view.updateProjectionMatrix();
  controls.update();

  const resize = () => {
    const { clientWidth: width, clientHeight: height } = stage;
    renderer.setSize(width, height, false);
    view.aspect = width / Math.max(1, height);
    view.updateProjectionMatrix();
  };
  new ResizeObserver(resize).observe(stage);
  resize();

  // Videos: wait (bounded) for each one's metadata so that seeks work from the start.
  const videos = videoStrip(config);
  await Promise.all(videos.map(({ video }) => (video.readyState >= 1 ? null
    : withTimeout(once(video, ['loadedmetadata', 'error']), WAIT_MS))));

  const videoTime = (frame, camera) => timestamps[frame] - camera.time_offset;
  const clampToVideo = (entry, time) => {
    const duration = Number.isFinite(entry.video.duration) ? entry.video.duration : Infinity;
    const inside = time >= 0 && time <= duration;
    entry.figure.classList.toggle('out-of-range', !inside);
    return Math.min(Math.max(time, 0), Math.max(0, duration - SEEK_EPSILON));
  };
  const seekVideos = (timeOf) => Promise.all(videos.map((entry) => {
    if (entry.video.readyState < 1 || entry.video.error) return null;
    const seeked = withTimeout(once(entry.video, ['seeked', 'error']), WAIT_MS);
    entry.video.currentTime = clampToVideo(entry, timeOf(entry.camera));
    return seeked;
  }));

  const scrub = $('scrub');
  const label = $('frame-label');
  const showFrame = (frame) => {
    scrub.value = String(frame);
    const confidence = config.frame_confidence ? `, confidence ${config.frame_confidence[frame].toFixed(2)}` : '';
    label.textContent = `frame ${frame} / ${frameCount - 1}, t ${times[frame].toFixed(2)} s${confidence}`;
  };
  const render = () => renderer.render(scene, view);

  let clock = null; // animation time while playing
  let last = 0;
  const frameAt = (time) => {
    let frame = 0;
    while (frame + 1 < frameCount && times[frame + 1] <= time + 1e-9) frame++;
    return frame;
  };

  async function setFrame(index) {
    pause();
    const frame = Math.min(Math.max(Math.round(Number(index)), 0), frameCount - 1);
    api.frame = frame;
    sampleAnimation(times[frame]);
    showFrame(frame);
    await seekVideos((camera) => videoTime(frame, camera) + SEEK_EPSILON);
    render();
    return frame;
  }

  function play() {
    if (api.playing) return;
    api.playing = true;
    $('play').textContent = '❚❚ pause';
    clock = api.frame >= frameCount - 1 ? times[0] : times[api.frame];
    last = performance.now();
    seekVideos((camera) => timestamps[0] + clock - times[0] - camera.time_offset + SEEK_EPSILON);
    for (const { video } of videos) video.play().catch(() => {});
  }

  function pause() {
    if (!api.playing) return;
    api.playing = false;
    $('play').textContent = '▶ play';
    for (const { video } of videos) video.pause();
  }

  function tick(now) {
    if (api.playing) {
      clock += (now - last) / 1000;
      if (clock > times[frameCount - 1]) { // loop
        clock = times[0];
        seekVideos((camera) => videoTime(0, camera) + SEEK_EPSILON);
      }
      sampleAnimation(clock);
      api.frame = frameAt(clock);
      showFrame(api.frame);
      for (const entry of videos) {
        const wanted = timestamps[0] + clock - times[0] - entry.camera.time_offset;
        const time = clampToVideo(entry, wanted);
        if (time !== wanted) {
          entry.video.pause();
        } else if (Math.abs(entry.video.currentTime - wanted) > MAX_DRIFT) {
          entry.video.currentTime = wanted;
        }
        if (time === wanted && entry.video.paused && !entry.video.seeking) entry.video.play().catch(() => {});
      }
    }
    last = now;
    controls.update();
    render();
    requestAnimationFrame(tick);
  }

  scrub.max = String(frameCount - 1);
  scrub.disabled = false;
  scrub.addEventListener('input', () => { setFrame(scrub.value).catch(fail); });
  $('play').disabled = false;
  $('play').addEventListener('click', () => (api.playing ? pause() : play()));
  $('skeleton').addEventListener('change', (event) => { skeleton.visible = event.target.checked; });

  Object.assign(api, {
    frameCount,
    setFrame,
    play,
    pause,
    boneNames: () => config.bones.slice(),
    boneWorldPosition(name) {
      const node = nodes.get(name);
      return node ? node.getWorldPosition(new THREE.Vector3()).toArray() : null;
    },
    morphWeights() {
      const weights = {};
      for (const [name, index] of Object.entries(mesh.morphTargetDictionary || {})) {
        weights[name] = mesh.morphTargetInfluences[index];
      }
      return weights;
    },
    videoTimes: () => Object.fromEntries(videos.map(({ camera, video }) => [camera.name, video.currentTime])),
    expectedVideoTimes: (frame) => Object.fromEntries(videos.map(({ camera }) => [camera.name, videoTime(frame, camera)])),
    pixelStats() {
      render();
      const gl = renderer.getContext();
      const width = gl.drawingBufferWidth;
      const height = gl.drawingBufferHeight;
      const pixels = new Uint8Array(width * height * 4);
      gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, pixels);
      const reference = [(BACKGROUND >> 16) & 255, (BACKGROUND >> 8) & 255, BACKGROUND & 255]; // sRGB, as drawn
      let differing = 0;
      let sum = 0;
      let sumSquares = 0;
      const count = width * height;
      for (let p = 0; p < count * 4; p += 4) {
        const luma = 0.299 * pixels[p] + 0.587 * pixels[p + 1] + 0.114 * pixels[p + 2];
        sum += luma;
        sumSquares += luma * luma;
        if (Math.abs(pixels[p] - reference[0]) + Math.abs(pixels[p + 1] - reference[1])
          + Math.abs(pixels[p + 2] - reference[2]) > 30) differing++;
      }
      const mean = sum / count;
      return { width, height, differing: differing / count, std: Math.sqrt(Math.max(0, sumSquares / count - mean * mean)) };
    },
  });
  await setFrame(0);
  requestAnimationFrame(tick);
  api.ready = true;
  const missing = config.missing_videos.length ? `; no video for ${config.missing_videos.join(', ')}` : '';
  setStatus(`${frameCount} frames, ${config.cameras.length} camera(s)${missing}`);
}

main().catch(fail);
