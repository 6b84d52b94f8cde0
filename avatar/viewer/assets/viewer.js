/*
 * avatar viewer: shows the GLB embedded in this page with three.js (the global AvatarThree,
 * inlined just before this script), lets the user orbit it, plays poses through its skeleton
 * and its face's morph targets. Nothing is fetched: the GLB is base64 text in the page and the
 * texture is decoded from it into a blob: URL. Inlined into the page by avatar.viewer.
 *
 * The pose controls map poses to bones by name substrings (case-insensitive, separators
 * ignored), so they work on any skinned GLB: our 104-joint body rig (upperarm01.L, neck01,
 * head, ...), Mixamo-style (mixamorig:LeftArm, ...), VRM-style (leftUpperArm, ...). A bone a
 * GLB lacks is skipped, a pose with no bone at all is hidden, a GLB with no skin hides the pose
 * controls. Poses rotate bones about WORLD axes (the glTF frame: +Y up, the model facing +Z),
 * and arms are aimed at world directions, so the result does not depend on a rig's bone axes
 * or on its rest pose (A-pose or T-pose). Sides come from the bones' world x, not their names.
 *
 * State for tests and tools: window.avatarViewer (ready, error, bones, morphTargets, ...).
 */
(function () {
  'use strict';

  /** Shared state, read by tests (tests/test_viewer.py) and by the buttons below. */
  const state = window.avatarViewer = {
    ready: false,        // true once the model is loaded and a first frame is drawn
    error: null,         // a message when the 3D view cannot be shown
    bones: 0,            // unique bones over all skinned meshes
    boneNames: [],
    skinnedMeshes: 0,
    meshes: 0,
    triangles: 0,
    morphTargets: [],    // morph target names found via mesh.morphTargetDictionary
    poses: [],           // poses that have at least one bone in this GLB
    mapped: {},          // pose role -> bone names it drives
    pose: 'rest',
    poseWeight: 0,       // 0 -> 1 while a pose blends in
    view: 'body',
    renders: 0,          // frames drawn so far
  };

  const stage = document.getElementById('viewer-stage');
  const status = document.getElementById('viewer-status');
  const info = document.getElementById('viewer-info');

  /** Shows a message over the 3D view and records it (never throws). */
  function fail(message) {
    state.error = String(message);
    if (status) {
      status.textContent = state.error;
      status.hidden = false;
      status.classList.add('error');
    }
    console.error('avatar viewer: ' + state.error);
  }

  const T = window.AvatarThree;
  const glbNode = document.getElementById('avatar-glb');
  /** The page's settings from avatar.viewer: {title, kind, view: 'body' | 'face'}. */
  let config = {};
  try {
    const node = document.getElementById('avatar-viewer-config');
    config = node ? JSON.parse(node.textContent) : {};
  } catch (err) {
    config = {};
  }
  if (!stage || !glbNode) {
    return; // not a viewer page
  }
  if (!T) {
    fail('three.js is missing from this page.');
    return;
  }

  /** The embedded GLB: base64 text -> ArrayBuffer (atob: no fetch, works from file://). */
  function decodeGlb() {
    const text = glbNode.textContent.replace(/\s+/g, '');
    const binary = atob(text);
    const bytes = new Uint8Array(binary.length);
    for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
    return bytes.buffer;
  }

  // --- renderer, scene, camera, lights ---------------------------------------------------
  let renderer;
  try {
    // preserveDrawingBuffer: the canvas can be read back (screenshots, canvas.toDataURL).
    renderer = new T.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    fail('The 3D view needs WebGL, which this browser does not provide (' + err.message + ').');
    return;
  }
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.outputColorSpace = T.SRGBColorSpace;
  renderer.toneMapping = T.NeutralToneMapping;  // keeps the photo texture's colours close
  renderer.toneMappingExposure = 1.0;
  stage.appendChild(renderer.domElement);

  const scene = new T.Scene();
  scene.background = new T.Color(0xe9edf2);
  const camera = new T.PerspectiveCamera(30, 1, 0.01, 100);
  const controls = new T.OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;  // render on demand: no inertia frames to keep drawing

  // A soft sky/ground fill plus a key light from the front right and a rim light from behind.
  scene.add(new T.HemisphereLight(0xffffff, 0x8d8a85, 1.6));
  const key = new T.DirectionalLight(0xffffff, 1.9);
  const fill = new T.DirectionalLight(0xffffff, 0.6);
  const rim = new T.DirectionalLight(0xffffff, 0.9);
  scene.add(key, fill, rim, key.target, fill.target, rim.target);

  let needsRender = true;
  function requestRender() { needsRender = true; }
  controls.addEventListener('change', requestRender);

  /** Keeps the drawing buffer the size of its box (CSS pixels x device pixel ratio). */
  function resize() {
    const w = Math.max(1, stage.clientWidth), h = Math.max(1, stage.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    requestRender();
  }
  if (window.ResizeObserver) new ResizeObserver(resize).observe(stage);
  window.addEventListener('resize', resize);
  resize();

  // --- bones by name ----------------------------------------------------------------------
  /** A bone name lower-cased with separators dropped: 'mixamorig:LeftArm' -> 'mixamorigleftarm'. */
  function norm(name) { return String(name || '').toLowerCase().replace(/[^a-z0-9]/g, ''); }

  /** Pose roles: name substrings to look for (first = preferred) and substrings to avoid. */
  const ROLES = {
    clavicle: { find: ['clavicle', 'shoulder', 'collar'], avoid: ['twist', 'end'] },
    upperArm: { find: ['upperarm', 'uparm', 'leftarm', 'rightarm', 'arml', 'armr'],
                avoid: ['twist', 'forearm', 'lowerarm', 'end'] },
    lowerArm: { find: ['lowerarm', 'forearm', 'elbow'], avoid: ['twist', 'end'] },
    thigh: { find: ['upperleg', 'thigh', 'upleg'], avoid: ['twist', 'end'] },
    calf: { find: ['lowerleg', 'calf', 'shin', 'knee', 'leftleg', 'rightleg'],
            avoid: ['twist', 'upleg', 'upperleg', 'end'] },
    neck: { find: ['neck'], avoid: ['end'] },
    head: { find: ['head'], avoid: ['headtop', 'headend', 'end', 'eye', 'jaw'] },
  };

  const _v1 = new T.Vector3(), _v2 = new T.Vector3();

  /**
   * Finds the bones of each role: for a sided role one bone per side (x > 0 is the model's
   * left when it faces +Z), the first in skeleton order that matches the earliest pattern
   * with a hit on that side; for neck/head the first match. Returns {role: {left, right} | bone}.
   */
  function mapBones(bones, centreX, scale) {
    const byRole = {};
    const names = bones.map((b) => norm(b.name));
    /** Bones matching ``pattern`` of ``role`` (and none of its other-part substrings). */
    function matches(role, pattern) {
      const spec = ROLES[role];
      return bones.filter((b, i) => names[i].includes(pattern) &&
                          !spec.avoid.some((a) => !pattern.includes(a) && names[i].includes(a)));
    }
    for (const role of ['clavicle', 'upperArm', 'lowerArm', 'thigh', 'calf']) {
      const found = {};
      for (const pattern of ROLES[role].find) {  // earliest pattern first, per side
        for (const bone of matches(role, pattern)) {
          const dx = bone.getWorldPosition(_v1).x - centreX;
          if (Math.abs(dx) < 0.01 * scale) continue;  // on the mid-line: not a sided bone
          const side = dx > 0 ? 'left' : 'right';
          if (!found[side]) found[side] = bone;
        }
        if (found.left && found.right) break;
      }
      if (found.left || found.right) byRole[role] = found;
    }
    for (const role of ['neck', 'head']) {
      for (const pattern of ROLES[role].find) {
        const hit = matches(role, pattern)[0];
        if (hit) { byRole[role] = hit; break; }
      }
    }
    return byRole;
  }

  /** The first child bone of ``bone`` (where it points), or null. */
  function childBone(bone) {
    return bone.children.find((c) => c.isBone) || null;
  }

  // --- posing: rotations about world axes ---------------------------------------------------
  const X = new T.Vector3(1, 0, 0), Y = new T.Vector3(0, 1, 0), Z = new T.Vector3(0, 0, 1);
  const _pq = new T.Quaternion(), _r = new T.Quaternion(), _q = new T.Quaternion();
  const DEG = Math.PI / 180;

  /** Applies the world-frame rotation ``rot`` to ``bone`` (keeping its parent as posed). */
  function applyWorld(bone, rot) {
    if (bone.parent) bone.parent.getWorldQuaternion(_pq); else _pq.identity();
    _q.copy(_pq).invert().multiply(rot).multiply(_pq);  // world rotation in the parent frame
    bone.quaternion.premultiply(_q).normalize();
  }

  /** Rotates ``bone`` by ``angle`` radians about the world axis ``axis``. */
  function rotateWorld(bone, axis, angle) {
    if (!bone || !angle) return;
    applyWorld(bone, _r.setFromAxisAngle(axis, angle));
  }

  /** Turns ``bone`` so it points (towards its first child) along ``dir``, by ``amount`` 0..1. */
  function aimWorld(bone, dir, amount) {
    const child = bone && childBone(bone);
    if (!child || !amount) return;
    const from = child.getWorldPosition(_v2).sub(bone.getWorldPosition(_v1));
    if (from.lengthSq() < 1e-12) return;
    from.normalize();
    const full = new T.Quaternion().setFromUnitVectors(from, dir.clone().normalize());
    applyWorld(bone, new T.Quaternion().slerp(full, amount));
  }

  /** Both sides of a sided role, with s = +1 for the model's left (x > 0), -1 for its right. */
  function sides(pair) {
    const out = [];
    if (pair && pair.left) out.push([pair.left, 1]);
    if (pair && pair.right) out.push([pair.right, -1]);
    return out;
  }

  /** The poses: apply(w, t, B) with blend weight w (0..1), seconds t since it began. */
  const POSES = {
    rest: { label: 'Rest', roles: [], cyclic: false, apply() {} },
    arms_up: {
      label: 'Arms up', roles: ['upperArm'], cyclic: false,
      apply(w, t, B) {
        for (const [bone, s] of sides(B.clavicle)) rotateWorld(bone, Z, s * 18 * DEG * w);
        for (const [bone, s] of sides(B.upperArm)) aimWorld(bone, new T.Vector3(0.3 * s, 1, 0.05), w);
        for (const [bone, s] of sides(B.lowerArm)) aimWorld(bone, new T.Vector3(0.25 * s, 1, 0.1), w);
      },
    },
    walk: {
      label: 'Walk', roles: ['thigh', 'upperArm'], cyclic: true,
      apply(w, t, B) {
        const phase = 2 * Math.PI * t / 1.2;  // one stride in 1.2 s
        const swing = Math.sin(phase);
        for (const [bone, s] of sides(B.thigh)) rotateWorld(bone, X, -s * 28 * DEG * swing * w);
        for (const [bone, s] of sides(B.calf)) {
          const forward = Math.max(0, s * swing);  // the knee bends as the leg swings forward
          rotateWorld(bone, X, (6 + 40 * forward) * DEG * w);
        }
        for (const [bone, s] of sides(B.upperArm)) {
          aimWorld(bone, new T.Vector3(0.12 * s, -1, 0), w);        // arms down by the sides
          rotateWorld(bone, X, s * 22 * DEG * swing * w);           // and swing against the legs
        }
        for (const [bone] of sides(B.lowerArm)) rotateWorld(bone, X, -18 * DEG * w);
      },
    },
    turn_head: {
      label: 'Turn head', roles: ['head', 'neck'], cyclic: true,
      apply(w, t, B) {
        const angle = 55 * DEG * Math.sin(2 * Math.PI * t / 3.0) * w;  // left-right in 3 s
        if (B.neck && B.head) {
          rotateWorld(B.neck, Y, 0.4 * angle);
          rotateWorld(B.head, Y, 0.6 * angle);
        } else {
          rotateWorld(B.head || B.neck, Y, angle);
        }
      },
    },
  };

  // --- face: morph targets --------------------------------------------------------------------
  /** Expression groups played by "Play expressions": names that move together. */
  const FACE_GROUPS = [['jawOpen'], ['mouthSmileLeft', 'mouthSmileRight'],
                       ['eyeBlinkLeft', 'eyeBlinkRight'], ['browInnerUp'], ['mouthPucker'],
                       ['mouthFunnel']];
  const FACE_STEP = 1.2;  // seconds per expression

  // --- load the model --------------------------------------------------------------------------
  let B = {};               // role -> bones
  let restPose = new Map(); // bone -> rest quaternion
  let morphMeshes = [];
  let faceSliders = {};
  let faceGroups = [];
  let poseDef = null, poseStart = 0, facePlaying = false, faceStart = 0;
  let frozenTime = null;    // seconds; set by avatarViewer.setTime() for still screenshots
  let bodyView = null, faceView = null;
  const clockStart = performance.now();
  function now() { return frozenTime !== null ? frozenTime : (performance.now() - clockStart) / 1000; }

  function resetBones() { restPose.forEach((q, bone) => bone.quaternion.copy(q)); }

  function setMorph(name, value) {
    for (const mesh of morphMeshes) {
      const i = mesh.morphTargetDictionary[name];
      if (i !== undefined) mesh.morphTargetInfluences[i] = value;
    }
    if (faceSliders[name]) faceSliders[name].value = String(value);
    requestRender();
  }

  /** Points the camera at a saved view {target, position}. */
  function setView(name) {
    const v = name === 'face' && faceView ? faceView : bodyView;
    if (!v) return;
    state.view = v === faceView ? 'face' : 'body';
    camera.position.copy(v.position);
    controls.target.copy(v.target);
    controls.update();
    document.querySelectorAll('[data-view]').forEach((b) => {
      b.classList.toggle('active', b.dataset.view === state.view);
    });
    requestRender();
  }

  function setPose(name) {
    const def = POSES[name];
    if (!def || (name !== 'rest' && !state.poses.includes(name))) return false;
    state.pose = name;
    poseDef = def;
    poseStart = now();
    state.poseWeight = name === 'rest' ? 1 : 0;
    resetBones();
    document.querySelectorAll('[data-pose]').forEach((b) => {
      b.classList.toggle('active', b.dataset.pose === name);
    });
    requestRender();
    return true;
  }

  function playFace(on) {
    facePlaying = on;
    faceStart = now();
    if (!on) state.morphTargets.forEach((n) => setMorph(n, 0));
    requestRender();
  }

  /** Advances the pose and face animations; true while something moves (keep drawing). */
  function animate() {
    let moving = false;
    const t = now();
    if (poseDef && state.pose !== 'rest') {
      const el = Math.max(0, t - poseStart);
      const r = Math.min(1, el / 0.6);
      const w = r * r * (3 - 2 * r);  // smoothstep blend-in
      resetBones();
      poseDef.apply(w, el, B);
      const wasSettled = state.poseWeight === 1 && !poseDef.cyclic;
      state.poseWeight = r;
      moving = poseDef.cyclic ? frozenTime === null : !wasSettled;
    }
    if (facePlaying && faceGroups.length) {
      const el = Math.max(0, t - faceStart);
      const k = Math.floor(el / FACE_STEP) % faceGroups.length;
      const value = Math.sin(Math.PI * ((el % FACE_STEP) / FACE_STEP));
      state.morphTargets.forEach((n) => setMorph(n, 0));
      faceGroups[k].forEach((n) => setMorph(n, value));
      moving = moving || frozenTime === null;
    }
    return moving;
  }

  function loop() {
    requestAnimationFrame(loop);
    const moving = animate();
    if (!moving && !needsRender) return;
    needsRender = false;
    renderer.render(scene, camera);
    state.renders++;
  }

  /** Builds the pose buttons' visibility, the morph sliders and the camera views. */
  function setUp(gltf) {
    const model = gltf.scene;
    scene.add(model);
    model.updateMatrixWorld(true);

    const bones = [];
    const seen = new Set();
    model.traverse((o) => {
      if (o.isMesh) {
        state.meshes++;
        const g = o.geometry;
        state.triangles += g.index ? g.index.count / 3 : (g.attributes.position ? g.attributes.position.count / 3 : 0);
        if (o.morphTargetDictionary && Object.keys(o.morphTargetDictionary).length) morphMeshes.push(o);
      }
      if (o.isSkinnedMesh) {
        state.skinnedMeshes++;
        o.frustumCulled = false;  // a posed limb may leave the rest-pose bounds
        for (const b of o.skeleton.bones) {
          if (!seen.has(b)) { seen.add(b); bones.push(b); }
        }
      }
    });
    state.bones = bones.length;
    state.boneNames = bones.map((b) => b.name);
    bones.forEach((b) => restPose.set(b, b.quaternion.clone()));

    // Framing: the bounding box of the (skinned) model in its rest pose.
    const box = new T.Box3().setFromObject(model);
    if (box.isEmpty()) box.set(new T.Vector3(-0.5, 0, -0.5), new T.Vector3(0.5, 1.7, 0.5));
    const size = box.getSize(new T.Vector3());
    const centre = box.getCenter(new T.Vector3());
    const scale = Math.max(size.x, size.y, size.z) || 1;

    B = bones.length ? mapBones(bones, centre.x, scale) : {};
    for (const [role, v] of Object.entries(B)) {
      state.mapped[role] = v.isBone ? [v.name] : [v.left, v.right].filter(Boolean).map((b) => b.name);
    }
    state.poses = Object.keys(POSES).filter((p) => p !== 'rest' && POSES[p].roles.some((r) => B[r]));
    const poseBox = document.getElementById('pose-controls');
    if (poseBox) {
      poseBox.hidden = state.poses.length === 0;
      poseBox.querySelectorAll('[data-pose]').forEach((b) => {
        b.hidden = b.dataset.pose !== 'rest' && !state.poses.includes(b.dataset.pose);
        b.addEventListener('click', () => { playFace(false); setPose(b.dataset.pose); });
      });
    }

    // Ground disc under the feet, lights placed around the model at its scale.
    const ground = new T.Mesh(new T.CircleGeometry(scale * 0.9, 64),
                              new T.MeshStandardMaterial({ color: 0xd5d9de, roughness: 1, metalness: 0 }));
    ground.rotation.x = -Math.PI / 2;
    ground.position.set(centre.x, box.min.y - 0.002 * scale, centre.z);
    scene.add(ground);
    for (const [light, x, y, z] of [[key, 1.2, 1.6, 2.2], [fill, -1.8, 0.8, 1.2], [rim, -0.6, 1.4, -2.2]]) {
      light.position.set(centre.x + x * scale, centre.y + y * scale, centre.z + z * scale);
      light.target.position.copy(centre);
    }
    camera.near = scale / 200;
    camera.far = scale * 50;
    camera.updateProjectionMatrix();

    // Body view: the whole model from the front (+Z) with headroom for raised arms.
    const fov = camera.fov * DEG;
    const height = size.y * 1.3;
    const dist = Math.max(height / 2 / Math.tan(fov / 2), size.x * 1.2 / 2 / Math.tan(fov / 2) / Math.max(camera.aspect, 0.3));
    const target = new T.Vector3(centre.x, box.min.y + size.y * 0.56, centre.z);
    bodyView = { target, position: target.clone().add(new T.Vector3(0, size.y * 0.04, dist + size.z / 2)) };
    controls.minDistance = scale * 0.1;
    controls.maxDistance = scale * 10;

    // Face view: in front of the head bone (a little above it: on a human rig the bone sits
    // at the skull's base, about nose height); the view spans about a third of the height.
    if (B.head) {
      const head = B.head.getWorldPosition(new T.Vector3());
      const faceTarget = new T.Vector3(centre.x, head.y + 0.012 * size.y, head.z);
      const faceDist = 0.15 * size.y / Math.tan(fov / 2);
      faceView = { target: faceTarget, position: faceTarget.clone().add(new T.Vector3(0, 0, faceDist + 0.05 * size.y)) };
    }
    document.querySelectorAll('[data-view]').forEach((b) => {
      if (b.dataset.view === 'face') b.hidden = !faceView;
      b.addEventListener('click', () => setView(b.dataset.view));
    });

    // Morph targets: one slider each, in the file's order, plus "play" and "neutral".
    const names = [];
    for (const mesh of morphMeshes) {
      const entries = Object.entries(mesh.morphTargetDictionary).sort((a, b) => a[1] - b[1]);
      for (const [name] of entries) if (!names.includes(name)) names.push(name);
    }
    state.morphTargets = names;
    const morphBox = document.getElementById('morph-controls');
    const sliderBox = document.getElementById('morph-sliders');
    if (morphBox && sliderBox && names.length) {
      morphBox.hidden = false;
      for (const name of names) {
        const label = document.createElement('label');
        const text = document.createElement('span');
        text.textContent = name;
        const input = document.createElement('input');
        input.type = 'range'; input.min = '0'; input.max = '1'; input.step = '0.01'; input.value = '0';
        input.dataset.morph = name;
        input.addEventListener('input', () => { facePlaying = false; setMorph(name, parseFloat(input.value)); });
        label.append(text, input);
        sliderBox.appendChild(label);
        faceSliders[name] = input;
      }
      faceGroups = FACE_GROUPS.map((g) => g.filter((n) => names.includes(n))).filter((g) => g.length);
      const grouped = new Set(faceGroups.flat());
      names.filter((n) => !grouped.has(n)).forEach((n) => faceGroups.push([n]));
      morphBox.querySelectorAll('[data-face]').forEach((b) => {
        b.addEventListener('click', () => {
          playFace(b.dataset.face === 'play');
          if (b.dataset.face === 'play' && faceView) setView('face');
        });
      });
    }

    const parts = [state.triangles.toLocaleString('en-US') + ' triangles'];
    if (state.bones) parts.push(state.bones + ' bones');
    if (names.length) parts.push(names.length + ' morph targets');
    if (info) info.textContent = parts.join(' \u00b7 ') + ' \u2014 drag to orbit, scroll to zoom, right-drag to pan';

    setView(config.view === 'face' ? 'face' : 'body');  // a face close-up opens on the face
    setPose('rest');
    if (status) status.hidden = true;
  }

  // The public API (tests, screenshots, the console).
  state.setPose = setPose;
  state.setMorph = setMorph;
  state.setView = setView;
  state.playFace = playFace;
  /**
   * Freezes the animation at ``seconds`` after the current pose began (the face animation, if
   * playing, restarts with it), for still screenshots; null lets the clock run again.
   */
  state.setTime = (seconds) => {
    if (seconds === null) {
      frozenTime = null;
    } else {
      frozenTime = poseStart + Number(seconds);
      faceStart = poseStart;
    }
    requestRender();
  };

  let buffer;
  try {
    buffer = decodeGlb();
  } catch (err) {
    fail('The embedded model could not be decoded (' + err.message + ').');
    return;
  }
  const loader = new T.GLTFLoader();
  loader.parse(buffer, '', (gltf) => {
    try {
      setUp(gltf);
    } catch (err) {
      fail('The model could not be shown (' + err.message + ').');
      return;
    }
    requestAnimationFrame(() => {
      renderer.render(scene, camera);
      state.renders++;
      state.ready = true;
      window.dispatchEvent(new Event('avatar-viewer-ready'));
      requestAnimationFrame(loop);
    });
  }, (err) => fail('The model could not be loaded (' + (err && err.message ? err.message : err) + ').'));
})();
