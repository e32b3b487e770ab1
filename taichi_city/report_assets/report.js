// The inspection report's page: decodes the data block, builds the scene (instanced walls and roofs, one
// line per route) and the side panel, and redraws only when something changed. Data layout: see
// taichi_city/report.py (report_data).
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const TYPES = { u1: Uint8Array, u2: Uint16Array, u4: Uint32Array, i4: Int32Array, f4: Float32Array };
  const fmt = (v, digits = 0) => v.toLocaleString("en-US", { minimumFractionDigits: digits, maximumFractionDigits: digits });
  const pct = (v) => (100 * v).toFixed(1) + " %";
  const rgb = (c) => `rgb(${c[0]},${c[1]},${c[2]})`;
  const unit = (c) => c.map((v) => v / 255);

  function showMessage(text) {
    const m = $("message");
    m.textContent = text;
    m.style.display = "block";
  }

  function clock(seconds) {
    const s = Math.round(seconds), h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = s % 60;
    return (h ? h + ":" + String(m).padStart(2, "0") : String(m)) + ":" + String(r).padStart(2, "0");
  }

  async function unpack(p) {
    const bin = atob(p.b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    const out = new TYPES[p.dtype](await new Response(stream).arrayBuffer());
    if (out.length !== p.length) throw new Error(`data block: expected ${p.length} values, got ${out.length}`);
    return out;
  }

  // ---------------------------------------------------------------------------------------- data

  async function load() {
    const D = JSON.parse($("report-data").textContent);
    if (typeof DecompressionStream === "undefined") throw new Error("this browser has no DecompressionStream; use a current browser");
    const d = {
      D,
      cellBuilding: await unpack(D.cell_building),
      box: await unpack(D.building_box),
      walls: { base: await unpack(D.walls.base), shape: await unpack(D.walls.shape), cell: await unpack(D.walls.cell) },
      roofs: { base: await unpack(D.roofs.base), shape: await unpack(D.roofs.shape), building: await unpack(D.roofs.building) },
      lut: await unpack(D.colours.time_lut),
      routes: [],
    };
    for (const r of D.routes) {
      const moves = await unpack(r.moves);
      const T = moves.length + 1;
      const poses = new Int32Array(4 * T);
      const flownAt = new Float64Array(T), turnsAt = new Int32Array(T);
      // H headings (4, or 8: 45-degree yaws and diagonal moves of sqrt(2) m, with the route's own move table)
      const H = r.headings || 4, table = r.moves_table || D.moves_table;
      poses.set(r.start, 0);
      for (let t = 1; t < T; t++) {
        const m = table[moves[t - 1]];
        for (let a = 0; a < 3; a++) poses[4 * t + a] = poses[4 * (t - 1) + a] + m[a];
        poses[4 * t + 3] = (poses[4 * (t - 1) + 3] + m[3]) % H;
        const diagonal = m[0] !== 0 && m[1] !== 0;
        flownAt[t] = flownAt[t - 1] + (diagonal ? Math.SQRT2 : Math.abs(m[0]) + Math.abs(m[1]) + Math.abs(m[2]));
        turnsAt[t] = turnsAt[t - 1] + (m[3] ? 1 : 0);
      }
      d.routes.push({ ...r, H, T, poses, flownAt, turnsAt, step: await unpack(r.cell_step), visible: true });
    }
    d.nB = D.city.buildings;
    d.cellsPerBuilding = new Int32Array(d.nB);
    for (let c = 0; c < d.cellBuilding.length; c++) d.cellsPerBuilding[d.cellBuilding[c]]++;
    return d;
  }

  // ---------------------------------------------------------------------------------------- scene

  const VERTEX = `
    attribute vec3 aBase;
    attribute vec4 aShape;   // width, height, direction (0..3 walls, 4 roof), checker
    attribute float aBuilding;
  #ifdef ROOF
    attribute float aShare;
  #else
    attribute float aStep;
  #endif
    uniform float uTime, uHighlight, uRoofTint, uChecker;
    uniform vec3 uInspected, uMissed, uRoof;
    uniform vec4 uDirShade;
    varying vec3 vColour;
    void main() {
      int dir = int(aShape.z + 0.5);
      vec3 p;
      vec3 c;
  #ifdef ROOF
      p = aBase + vec3(position.x * aShape.x, position.y * aShape.y, 0.0);
      c = mix(uRoof, mix(mix(uMissed, uInspected, aShare), vec3(1.0), 0.35), uRoofTint);
  #else
      vec3 along = (dir == 0 || dir == 2) ? vec3(0.0, 1.0, 0.0) : vec3(1.0, 0.0, 0.0);
      p = aBase + along * (position.x * aShape.x) + vec3(0.0, 0.0, position.y * aShape.y);
      c = (aStep >= 0.0 && aStep <= uTime) ? uInspected : uMissed;
      if (aShape.w > 0.5) c *= uChecker;
      c *= uDirShade[dir];
  #endif
      if (uHighlight >= 0.0 && abs(aBuilding - uHighlight) > 0.5) c = mix(c, vec3(1.0), 0.72);
      vColour = c;
      gl_Position = projectionMatrix * modelViewMatrix * vec4(p, 1.0);
    }`;
  const FRAGMENT = `
    varying vec3 vColour;
    void main() { gl_FragColor = vec4(vColour, 1.0); }`;

  function quadGeometry(n) {
    const g = new THREE.InstancedBufferGeometry();
    g.setIndex([0, 1, 2, 0, 2, 3]);
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array([0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0]), 3));
    g.instanceCount = n;
    return g;
  }

  function buildScene(d, holder, onChange) {
    THREE.ColorManagement.enabled = false;
    const renderer = new THREE.WebGLRenderer({ antialias: true });
    renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    renderer.setClearColor(0xffffff, 1);
    holder.appendChild(renderer.domElement);
    const D = d.D, C = D.colours;
    const scene = new THREE.Scene();
    const camera = new THREE.PerspectiveCamera(D.view.vfov_deg, 1, 0.5, 10000);
    camera.up.set(0, 0, 1);

    const uniforms = {
      uTime: { value: 0 }, uHighlight: { value: -1 }, uRoofTint: { value: 0 }, uChecker: { value: C.checker },
      uInspected: { value: new THREE.Vector3(...unit(C.inspected)) }, uMissed: { value: new THREE.Vector3(...unit(C.missed)) },
      uRoof: { value: new THREE.Vector3(...unit(C.roof)) }, uDirShade: { value: new THREE.Vector4(...C.direction_shade) },
    };
    const material = (defines) => new THREE.ShaderMaterial({ uniforms, defines, vertexShader: VERTEX, fragmentShader: FRAGMENT, side: THREE.DoubleSide });

    // walls: one instance per cell rectangle (or per face), colour from the cell's step and uTime
    const W = d.walls, m = W.cell.length;
    const wallGeo = quadGeometry(m);
    wallGeo.setAttribute("aBase", new THREE.InstancedBufferAttribute(W.base, 3));
    wallGeo.setAttribute("aShape", new THREE.InstancedBufferAttribute(W.shape, 4));
    const wallBuilding = new Float32Array(m);
    for (let i = 0; i < m; i++) wallBuilding[i] = d.cellBuilding[W.cell[i]];
    wallGeo.setAttribute("aBuilding", new THREE.InstancedBufferAttribute(wallBuilding, 1));
    const wallStep = new THREE.InstancedBufferAttribute(new Float32Array(m), 1);
    wallGeo.setAttribute("aStep", wallStep);
    const walls = new THREE.Mesh(wallGeo, material({}));
    walls.frustumCulled = false;
    scene.add(walls);

    // roofs: runs of top faces along x
    const R = d.roofs, r = R.building.length;
    const roofGeo = quadGeometry(r);
    roofGeo.setAttribute("aBase", new THREE.InstancedBufferAttribute(R.base, 3));
    roofGeo.setAttribute("aShape", new THREE.InstancedBufferAttribute(R.shape, 4));
    roofGeo.setAttribute("aBuilding", new THREE.InstancedBufferAttribute(new Float32Array(R.building), 1));
    const roofShare = new THREE.InstancedBufferAttribute(new Float32Array(r), 1);
    roofGeo.setAttribute("aShare", roofShare);
    const roofs = new THREE.Mesh(roofGeo, material({ ROOF: 1 }));
    roofs.frustumCulled = false;
    scene.add(roofs);

    const [sx, sy, sz] = D.city.size;
    const ground = new THREE.Mesh(new THREE.PlaneGeometry(sx, sy), new THREE.MeshBasicMaterial({ color: new THREE.Color(...unit(C.ground)) }));
    ground.position.set(sx / 2, sy / 2, -0.02);
    scene.add(ground);

    const marker = Math.min(4, Math.max(0.8, Math.hypot(sx, sy) / 220));
    const start = D.city.start;
    const takeoff = new THREE.Mesh(new THREE.SphereGeometry(marker * 0.8, 20, 12), new THREE.MeshBasicMaterial({ color: new THREE.Color(...unit(C.takeoff)) }));
    takeoff.position.set(start[0] + 0.5, start[1] + 0.5, start[2] + 0.5);
    scene.add(takeoff);

    // routes: one LineSegments2 each (screen-space width), its drawn count following the slider
    for (const rt of d.routes) {
      const n = rt.T - 1;
      const pos = new Float32Array(6 * n);
      for (let t = 0; t < n; t++) {
        for (let a = 0; a < 3; a++) {
          pos[6 * t + a] = rt.poses[4 * t + a] + 0.5;
          pos[6 * t + 3 + a] = rt.poses[4 * (t + 1) + a] + 0.5;
        }
      }
      const geo = new THREE.LineSegmentsGeometry();
      geo.setPositions(pos);
      rt.lineGeo = geo;
      rt.line = new THREE.LineSegments2(geo, new THREE.LineMaterial({ vertexColors: true, linewidth: Number($("line-width").value), worldUnits: false }));
      rt.line.frustumCulled = false;
      scene.add(rt.line);
      const cone = new THREE.ConeGeometry(marker, marker * 3, 16);
      cone.rotateZ(-Math.PI / 2); // the cone points along +x: yaw 0
      rt.drone = new THREE.Mesh(cone, new THREE.MeshBasicMaterial({ color: new THREE.Color(...unit(rt.colour)) }));
      scene.add(rt.drone);
    }

    const controls = new THREE.OrbitControls(camera, renderer.domElement);
    controls.screenSpacePanning = true;
    controls.zoomToCursor = true;
    controls.addEventListener("change", onChange);

    let width = 1, height = 1;
    const resize = () => {
      width = Math.max(1, holder.clientWidth);
      height = Math.max(1, holder.clientHeight);
      renderer.setSize(width, height, false);
      camera.aspect = width / height;
      camera.updateProjectionMatrix();
      for (const rt of d.routes) rt.line.material.resolution.set(width, height);
      onChange();
    };
    new ResizeObserver(resize).observe(holder);
    resize();

    function setPathColours(mode) {
      for (const rt of d.routes) {
        const n = rt.T - 1, col = new Float32Array(6 * n);
        for (let t = 0; t < n; t++) {
          let c;
          if (mode === "route") c = rt.colour;
          else {
            const k = 3 * Math.min(255, Math.floor((256 * t) / Math.max(1, n)));
            c = [d.lut[k], d.lut[k + 1], d.lut[k + 2]];
          }
          for (let e = 0; e < 2; e++) for (let a = 0; a < 3; a++) col[6 * t + 3 * e + a] = c[a] / 255;
        }
        rt.lineGeo.setColors(col);
      }
    }

    function frame(lo, hi, view) {
      // Aim from the direction `view` so the box's 8 corners fill FILL of the picture: start from its bounding
      // sphere, then a few rounds move the aim point (the far side projects smaller) and the distance.
      const FILL = 0.92, LIFT = 0.06; // share of the picture the box spans; its centre a little up, clear of the bar
      const corners = [];
      for (let k = 0; k < 8; k++) corners.push(new THREE.Vector3(k & 1 ? hi[0] : lo[0], k & 2 ? hi[1] : lo[1], k & 4 ? hi[2] : lo[2]));
      const target = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
      const radius = 0.5 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) + 1;
      const tanV = Math.tan((camera.fov * Math.PI) / 360), tanH = tanV * camera.aspect;
      let dist = radius / Math.min(tanV, tanH);
      const right = new THREE.Vector3(), up = new THREE.Vector3(), p = new THREE.Vector3();
      right.crossVectors(new THREE.Vector3(0, 0, 1), view).normalize();
      up.crossVectors(view, right).normalize();
      for (let round = 0; round < 8; round++) {
        let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
        const eye = target.clone().addScaledVector(view, dist);
        for (const c of corners) {
          p.subVectors(c, eye);
          const depth = -p.dot(view);
          if (depth <= 0) continue;
          const x = p.dot(right) / depth / tanH, y = p.dot(up) / depth / tanV;
          x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
        }
        if (!(x1 > x0)) break;
        target.addScaledVector(right, ((x0 + x1) / 2) * tanH * dist).addScaledVector(up, ((y0 + y1) / 2 - LIFT) * tanV * dist);
        dist *= Math.max((x1 - x0) / 2, (y1 - y0) / 2 + LIFT) / FILL;
      }
      camera.position.copy(target).addScaledVector(view, dist);
      camera.near = Math.max(0.1, dist / 2000);
      camera.far = dist * 10 + 1000;
      camera.updateProjectionMatrix();
      controls.target.copy(target);
      controls.update();
    }
    const az = (D.view.azimuth_deg * Math.PI) / 180, el = (D.view.elevation_deg * Math.PI) / 180;
    const oblique = new THREE.Vector3(Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el));
    const topDown = new THREE.Vector3(0, -1e-3, 1).normalize(); // north up on the screen
    const sceneBox = () => {
      const lo = [Infinity, Infinity, 0], hi = [-Infinity, -Infinity, 1];
      const add = (x, y, z) => {
        lo[0] = Math.min(lo[0], x); lo[1] = Math.min(lo[1], y);
        hi[0] = Math.max(hi[0], x); hi[1] = Math.max(hi[1], y); hi[2] = Math.max(hi[2], z);
      };
      for (let b = 0; b < d.nB; b++) { add(d.box[6 * b], d.box[6 * b + 1], 0); add(d.box[6 * b + 3], d.box[6 * b + 4], d.box[6 * b + 5]); }
      for (const rt of d.routes) if (rt.visible) for (let t = 0; t < rt.T; t++) add(rt.poses[4 * t] + 0.5, rt.poses[4 * t + 1] + 0.5, rt.poses[4 * t + 2] + 0.5);
      add(start[0] + 0.5, start[1] + 0.5, start[2] + 0.5);
      return [lo, hi];
    };
    const views = {
      oblique() { frame(...sceneBox(), oblique); },
      top() { frame(...sceneBox(), topDown); },
      building(b) {
        const k = 6 * b, m = 3 + 0.75 * Math.max(d.box[k + 3] - d.box[k], d.box[k + 4] - d.box[k + 1], d.box[k + 5]);
        frame([d.box[k] - m, d.box[k + 1] - m, 0], [d.box[k + 3] + m, d.box[k + 4] + m, d.box[k + 5]], oblique);
      },
    };

    function update(state) {
      uniforms.uTime.value = state.time;
      uniforms.uHighlight.value = state.selected;
      uniforms.uRoofTint.value = state.roofTint ? 1 : 0;
      if (state.combinedChanged) {
        const a = wallStep.array;
        for (let i = 0; i < m; i++) a[i] = state.combined[W.cell[i]];
        wallStep.needsUpdate = true;
      }
      if (state.roofTint) {
        const a = roofShare.array;
        for (let i = 0; i < r; i++) a[i] = state.share[R.building[i]];
        roofShare.needsUpdate = true;
      }
      for (const rt of d.routes) {
        const t = Math.min(state.time, rt.T - 1);
        rt.drone.visible = rt.visible;
        rt.line.visible = rt.visible && state.showPaths;
        rt.lineGeo.instanceCount = t;
        const p = 4 * t;
        rt.drone.position.set(rt.poses[p] + 0.5, rt.poses[p + 1] + 0.5, rt.poses[p + 2] + 0.5);
        rt.drone.rotation.z = (rt.poses[p + 3] * 2 * Math.PI) / rt.H;
      }
    }

    function pick(clientX, clientY) {
      // the building whose bounding box the ray under the pointer meets first (slab test), or -1
      const rect = renderer.domElement.getBoundingClientRect();
      const ndc = new THREE.Vector3(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1, 0.5);
      const o = camera.position, dir = ndc.unproject(camera).sub(o).normalize();
      let best = -1, bestT = Infinity;
      for (let b = 0; b < d.nB; b++) {
        let t0 = 0, t1 = Infinity;
        for (let a = 0; a < 3; a++) {
          const lo = a === 2 ? 0 : d.box[6 * b + a], hi = d.box[6 * b + 3 + a];
          const inv = 1 / dir.getComponent(a);
          let ta = (lo - o.getComponent(a)) * inv, tb = (hi - o.getComponent(a)) * inv;
          if (ta > tb) [ta, tb] = [tb, ta];
          t0 = Math.max(t0, ta);
          t1 = Math.min(t1, tb);
        }
        if (t0 <= t1 && t0 < bestT) { bestT = t0; best = b; }
      }
      return best;
    }

    function screenOf(x, y, z) {
      // client coordinates of a point in metres (for tests and scripts)
      const rect = renderer.domElement.getBoundingClientRect(), p = new THREE.Vector3(x, y, z).project(camera);
      return [rect.left + ((p.x + 1) / 2) * rect.width, rect.top + ((1 - p.y) / 2) * rect.height];
    }

    return { render: () => renderer.render(scene, camera), update, views, setPathColours, renderer, pick, screenOf };
  }

  // ---------------------------------------------------------------------------------------- page

  async function main() {
    const t0 = performance.now();
    const d = await load();
    const tLoaded = performance.now();
    const D = d.D, nCells = D.city.cells;
    const state = {
      time: 0, selected: -1, roofTint: false, playing: false, combined: new Float32Array(nCells), combinedChanged: true,
      showPaths: true, share: new Float32Array(d.nB), done: new Int32Array(d.nB), speed: D.speed_m_s, turn: D.turn_s, frames: 0,
    };
    const hook = { ready: false, state, frames: 0, timings: { decode_ms: tLoaded - t0 }, measure: location.hash.includes("measure") };
    window.report = hook;

    document.title = D.title;
    $("title").textContent = D.title;
    $("subtitle").textContent = `${D.city.name}: ${fmt(D.city.buildings)} buildings, ${fmt(nCells)} facade cells of ` +
      `${D.city.cell[0]} x ${D.city.cell[1]} m, field ${D.city.size.join(" x ")} m` + (D.city.description ? `. ${D.city.description}` : "");
    $("made").textContent = D.made;
    $("three-rev").textContent = THREE.REVISION;
    $("speed").value = D.speed_m_s;
    $("turn").value = D.turn_s;

    let view = null;
    let pending = false, last = 0;
    const requestRender = () => {
      if (!pending) { pending = true; requestAnimationFrame(draw); }
    };
    try {
      view = buildScene(d, $("canvas-holder"), requestRender);
      hook.timings.scene_ms = performance.now() - tLoaded;
    } catch (e) {
      showMessage("The 3D view needs WebGL 2, which this browser could not start (" + (e.message || e) + "). The figures and tables still work.");
      console.error(e);
    }

    // --- combined coverage of the visible routes, per building at the slider time
    const maxSteps = () => Math.max(1, ...d.routes.filter((r) => r.visible).map((r) => r.T - 1));
    function recombine() {
      const c = state.combined;
      c.fill(-1);
      for (const rt of d.routes) {
        if (!rt.visible) continue;
        const s = rt.step;
        for (let i = 0; i < nCells; i++) if (s[i] >= 0 && (c[i] < 0 || s[i] < c[i])) c[i] = s[i];
      }
      state.combinedChanged = true;
    }
    function countBuildings() {
      state.done.fill(0);
      const c = state.combined, t = state.time;
      let total = 0;
      for (let i = 0; i < nCells; i++) if (c[i] >= 0 && c[i] <= t) { state.done[d.cellBuilding[i]]++; total++; }
      for (let b = 0; b < d.nB; b++) state.share[b] = d.cellsPerBuilding[b] ? state.done[b] / d.cellsPerBuilding[b] : 0;
      return total;
    }

    // --- routes list
    const routesDiv = $("routes");
    d.routes.forEach((rt, i) => {
      const row = document.createElement("label");
      row.className = "route";
      const notes = Object.entries(rt.notes).map(([k, v]) => `${k}: ${v}`).join(" · ");
      row.innerHTML = `<input type="checkbox" checked><span><span class="swatch" style="background:${rgb(rt.colour)}"></span>` +
        `<b></b><small></small></span>`;
      row.querySelector("b").textContent = rt.name;
      row.querySelector("small").textContent = notes;
      row.querySelector("input").addEventListener("change", (ev) => setVisible(i, ev.target.checked));
      routesDiv.appendChild(row);
    });
    function setVisible(i, on) {
      d.routes[i].visible = on;
      routesDiv.children[i].querySelector("input").checked = on;
      recombine();
      const slider = $("time");
      const atEnd = Number(slider.value) >= Number(slider.max);
      slider.max = maxSteps();
      if (atEnd || state.time > slider.max) setTime(Number(slider.max));
      else changed();
      figures();
    }

    // --- figures table
    function figures() {
      const shown = d.routes.filter((r) => r.visible);
      const cols = shown.length ? shown : d.routes;
      const speed = Number($("speed").value) > 0 ? Number($("speed").value) : D.speed_m_s;
      const turn = Number($("turn").value) >= 0 ? Number($("turn").value) : D.turn_s;
      const lb = D.lower_bound_m;
      const rows = [
        ["path length", (r) => fmt(r.path_length_m) + " m"],
        ["steps", (r) => fmt(r.steps)],
        ["turns", (r) => fmt(r.turns)],
        [`flight time at ${speed} m/s` + (turn ? ` + ${turn} s per 90 deg of turning` : ""),
          (r) => clock(r.path_length_m / speed + r.turned_quarters * turn)],
        ["coverage", (r) => pct(r.coverage)],
        ["cells inspected", (r) => fmt(r.inspected) + " / " + fmt(nCells)],
        ["photos (inspecting poses)", (r) => fmt(r.photos)],
        ["collisions", (r) => fmt(r.collisions)],
        ["lower bound", () => (lb == null ? "-" : fmt(lb) + " m")],
        ["gap to the bound", (r) => (r.gap == null ? "-" : (r.gap >= 0 ? "+" : "") + (100 * r.gap).toFixed(1) + " %")],
        ["flown at the slider", (r) => fmt(r.flownAt[Math.min(state.time, r.T - 1)]) + " m"],
      ];
      const t = $("figures");
      t.innerHTML = "";
      const head = t.createTHead().insertRow();
      head.insertCell().textContent = "";
      for (const r of cols) {
        const th = document.createElement("th");
        th.innerHTML = `<span class="swatch" style="background:${rgb(r.colour)}"></span>`;
        th.append(r.name);
        head.appendChild(th);
      }
      const body = t.createTBody();
      for (const [label, f] of rows) {
        const tr = body.insertRow();
        tr.insertCell().textContent = label;
        for (const r of cols) tr.insertCell().textContent = f(r);
      }
      if (shown.length > 1) {
        const tr = body.insertRow();
        tr.insertCell().textContent = "visible routes together";
        const together = state.combined.reduce((n, s) => n + (s >= 0 ? 1 : 0), 0);
        const td = tr.insertCell();
        td.colSpan = cols.length;
        td.textContent = `${pct(together / nCells)} (${fmt(together)} cells)`;
      }
      const B = D.lower_bound;
      $("bound-note").textContent = lb == null ? "No lower bound computed." :
        `Lower bound: no route that inspects every cell under the env's rule is shorter (taichi_city.planners.lower_bound` +
        (B && B.unreachable_cells ? `; ${fmt(B.unreachable_cells)} cells cannot be seen from the start's free space and are left out` : "") +
        `). The gap is path / bound - 1, for complete routes only.`;
    }
    $("speed").addEventListener("input", figures);
    $("turn").addEventListener("input", figures);

    // --- legend
    const C = D.colours;
    const lut = [0, 64, 128, 192, 255].map((k) => rgb([d.lut[3 * k], d.lut[3 * k + 1], d.lut[3 * k + 2]]));
    $("legend").innerHTML =
      `<div><span class="swatch" style="background:${rgb(C.inspected)}"></span>facade cell inspected (by the slider time)</div>` +
      `<div><span class="swatch" style="background:${rgb(C.missed)}"></span>facade cell missed (not yet, or never)</div>` +
      `<div><span class="swatch" style="background:${rgb(C.roof)}"></span>roof (or tinted by its building's share)</div>` +
      `<div><span class="gradient" style="background:linear-gradient(90deg,${lut.join(",")})"></span>path by time: take-off to landing</div>` +
      `<div><span class="swatch" style="background:${rgb(C.takeoff)};border-radius:50%"></span>take-off; a cone in the route's colour is the drone at the slider time</div>`;

    // --- building table
    const tbody = $("buildings").tBodies[0];
    const rows = [];
    for (let b = 0; b < d.nB; b++) {
      const tr = document.createElement("tr");
      tr.innerHTML = `<td>${b}</td><td>${fmt(d.cellsPerBuilding[b])}</td><td></td><td></td>`;
      tr.addEventListener("click", () => select(state.selected === b ? -1 : b));
      tr.addEventListener("dblclick", () => { select(b); if (view) view.views.building(b); });
      rows.push(tr);
      tbody.appendChild(tr);
    }
    let sortKey = "b", sortUp = true;
    function sortRows() {
      const key = { b: (b) => b, cells: (b) => d.cellsPerBuilding[b], done: (b) => state.done[b], share: (b) => state.share[b] }[sortKey];
      const order = [...Array(d.nB).keys()].sort((a, b) => (key(a) - key(b)) * (sortUp ? 1 : -1) || a - b);
      for (const b of order) tbody.appendChild(rows[b]);
    }
    for (const th of $("buildings").tHead.rows[0].cells) {
      th.addEventListener("click", () => {
        sortUp = sortKey === th.dataset.key ? !sortUp : true;
        sortKey = th.dataset.key;
        sortRows();
      });
    }
    function tableValues() {
      for (let b = 0; b < d.nB; b++) {
        rows[b].cells[2].textContent = fmt(state.done[b]);
        rows[b].cells[3].textContent = pct(state.share[b]);
      }
      $("building-note").textContent = `(visible routes, at step ${fmt(state.time)})`;
    }
    function select(b, scroll = false) {
      if (state.selected >= 0) rows[state.selected].classList.remove("sel");
      state.selected = b;
      if (b >= 0) rows[b].classList.add("sel");
      if (b >= 0 && scroll) rows[b].scrollIntoView({ block: "nearest" });
      $("view-building").disabled = b < 0;
      requestRender();
    }

    // --- time slider and replay
    const slider = $("time");
    slider.max = maxSteps();
    const rates = [["whole flight in 20 s", 0], ["10 steps/s", 10], ["100 steps/s", 100], ["1,000 steps/s", 1000], ["10,000 steps/s", 10000]];
    for (const [label, v] of rates) $("rate").add(new Option(label, v));
    let pendingChange = false;
    function changed() {
      pendingChange = true;
      requestRender();
    }
    function setTime(t) {
      state.time = Math.max(0, Math.min(Number(slider.max), Math.round(t)));
      slider.value = state.time;
      changed();
    }
    slider.addEventListener("input", () => { state.playing = false; $("play").textContent = "\u25B6"; setTime(Number(slider.value)); });
    function togglePlay() {
      state.playing = !state.playing;
      if (state.playing && state.time >= Number(slider.max)) setTime(0);
      $("play").textContent = state.playing ? "\u23F8" : "\u25B6";
      last = performance.now();
      state.exact = state.time;
      requestRender();
    }
    $("play").addEventListener("click", togglePlay);
    window.addEventListener("keydown", (ev) => {
      if (ev.target.tagName === "INPUT" && ev.target.type !== "range") return;
      if (ev.code === "Space") { ev.preventDefault(); togglePlay(); }
      if (ev.code === "Escape") select(-1);
    });
    $("path-colour").value = d.routes.length > 1 ? "route" : "time";
    $("path-colour").addEventListener("change", (ev) => { if (view) view.setPathColours(ev.target.value); requestRender(); });
    $("line-width").addEventListener("change", (ev) => {
      for (const rt of d.routes) if (rt.line) rt.line.material.linewidth = Number(ev.target.value);
      requestRender();
    });
    $("show-paths").addEventListener("change", (ev) => { state.showPaths = ev.target.checked; requestRender(); });
    $("roof-tint").addEventListener("change", (ev) => { state.roofTint = ev.target.checked; changed(); });
    const pressed = (id) => { for (const b of ["view-oblique", "view-top"]) $(b).classList.toggle("on", b === id); };
    $("view-oblique").addEventListener("click", () => { if (view) view.views.oblique(); pressed("view-oblique"); });
    $("view-top").addEventListener("click", () => {
      if (view) view.views.top();
      pressed("view-top");
      $("roof-tint").checked = state.roofTint = true;
      changed();
    });
    if (view) {  // a click (not a drag) on a building picks it, as its table row does
      let down = null;
      const canvas = view.renderer.domElement;
      canvas.addEventListener("pointerdown", (ev) => { down = [ev.clientX, ev.clientY]; });
      canvas.addEventListener("pointerup", (ev) => {
        if (!down || Math.hypot(ev.clientX - down[0], ev.clientY - down[1]) > 4 || ev.button !== 0) return;
        const b = view.pick(ev.clientX, ev.clientY);
        select(b === state.selected ? -1 : b, true);
      });
    }
    $("view-building").addEventListener("click", () => { if (view && state.selected >= 0) view.views.building(state.selected); });

    function draw(now) {
      const start = performance.now();
      pending = false;
      if (state.playing) {
        const rate = Number($("rate").value) || Number(slider.max) / 20;
        state.exact = Math.min(Number(slider.max), state.exact + (rate * Math.min(0.25, (now - last) / 1000)));
        last = now;
        state.time = Math.floor(state.exact);
        slider.value = state.time;
        pendingChange = true;
        if (state.time >= Number(slider.max)) { state.playing = false; $("play").textContent = "\u25B6"; }
      }
      if (pendingChange) {
        const total = countBuildings();
        tableValues();
        figures();
        $("time-label").textContent = `step ${fmt(state.time)} / ${fmt(Number(slider.max))} · coverage ${pct(total / nCells)}`;
        pendingChange = false;
      }
      if (view) {
        view.update(state);
        state.combinedChanged = false;
        view.render();
      }
      if (view && hook.measure) view.renderer.getContext().finish(); // the time below then includes the GPU's work
      hook.timings.last_frame_ms = performance.now() - start;
      hook.frames = ++state.frames;
      if (state.playing) requestRender();
      if (!hook.ready) {
        hook.ready = true;
        hook.timings.first_frame_ms = hook.timings.last_frame_ms;
        hook.timings.ready_ms = performance.now() - t0;
        document.body.dataset.ready = "1";
      }
    }

    recombine();
    if (view) { view.setPathColours($("path-colour").value); view.views.oblique(); pressed("view-oblique"); }
    setTime(Number(slider.max));
    hook.setTime = setTime;
    hook.select = select;
    hook.pick = (x, y) => (view ? view.pick(x, y) : -1);
    hook.screenOf = (x, y, z) => (view ? view.screenOf(x, y, z) : null);
    hook.setVisible = setVisible;
    hook.view = (name) => $("view-" + name).click();
    hook.pose = (r, t) => {
      // route r at row t as decoded: voxel pose, metres flown and turns so far, the drone cone's yaw (radians)
      const rt = d.routes[r], p = 4 * t;
      return { pose: Array.from(rt.poses.slice(p, p + 4)), flown: rt.flownAt[t], turns: rt.turnsAt[t],
               drone_yaw: rt.drone ? rt.drone.rotation.z : null };
    };
  }

  main().catch((e) => {
    showMessage("The report could not start: " + (e && e.message ? e.message : e));
    console.error(e);
  });
})();
