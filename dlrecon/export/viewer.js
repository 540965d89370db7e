// dlrecon's offline 3D view of a run: the static map's points, the removed objects (toggled), the camera path.
// No network, no library: WebGL 1 points (round, depth-tested, sized by the Gaussians' extent), and a 2D-canvas
// painter's fallback where WebGL is unavailable. The scene is a JSON blob in the page (id "dlrecon-scene"), in the
// export's +Y-up levelled frame (export/frame.json). URL hash options (e.g. report.html#removed=all&renderer=2d):
//   removed=all|none|ID,ID   removed objects shown at start (default none)
//   path=0                   hide the camera path;  renderer=2d  force the 2D fallback
//   yaw=DEG&pitch=DEG&zoom=F the start view
(function () {
  "use strict";
  var root = document.getElementById("dlrecon-viewer");
  var blob = document.getElementById("dlrecon-scene");
  if (!root || !blob) return;
  var scene = JSON.parse(blob.textContent);

  function decode(b64, Type) {
    var bin = atob(b64), bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }
  function layer(item) {
    return {pos: decode(item.pos, Float32Array), col: decode(item.col, Uint8Array), size: decode(item.size, Float32Array),
            id: item.id, name: item.name, swatch: item.swatch, on: true};
  }
  var layers = [layer(scene.map)];
  layers[0].name = "static map";
  scene.removed.forEach(function (o) { var l = layer(o); l.removed = true; l.on = false; layers.push(l); });
  var path = decode(scene.path, Float32Array);

  var opts = {};
  location.hash.replace(/^#/, "").split("&").forEach(function (kv) {
    var p = kv.split("="); if (p[0]) opts[decodeURIComponent(p[0])] = decodeURIComponent(p[1] || "");
  });
  if (opts.removed) {
    var ids = opts.removed.split(",");
    layers.forEach(function (l) {
      if (l.removed) l.on = opts.removed === "all" || ids.indexOf(String(l.id)) >= 0;
    });
  }
  var showPath = opts.path !== "0";

  // ----- controls: one checkbox per layer, one for the path
  var canvas = root.querySelector("canvas");
  var panel = root.querySelector(".controls");
  function checkbox(label, checked, onchange, swatch) {
    var l = document.createElement("label"), c = document.createElement("input");
    c.type = "checkbox"; c.checked = checked;
    c.addEventListener("change", function () { onchange(c.checked); draw(); });
    l.appendChild(c);
    if (swatch) {
      var s = document.createElement("span");
      s.style.cssText = "display:inline-block;width:.8em;height:.8em;margin-left:.3em;background:" + swatch;
      l.appendChild(s);
    }
    l.appendChild(document.createTextNode(" " + label)); panel.appendChild(l);
    return c;
  }
  layers.forEach(function (l) {
    l.box = checkbox(l.removed ? "removed: " + l.name : l.name, l.on, function (v) { l.on = v; }, l.swatch);
  });
  checkbox("camera path", showPath, function (v) { showPath = v; });

  // ----- orbit camera around the map's centre (+Y up)
  var c = scene.center, radius = scene.radius;
  var yaw = parseFloat(opts.yaw || scene.yaw || 0) * Math.PI / 180;
  var pitch = parseFloat(opts.pitch || 30) * Math.PI / 180;
  var dist = radius * 2.2 / parseFloat(opts.zoom || 1);
  var target = [c[0], c[1], c[2]];

  function eye() {
    return [target[0] + dist * Math.cos(pitch) * Math.sin(yaw), target[1] + dist * Math.sin(pitch),
            target[2] + dist * Math.cos(pitch) * Math.cos(yaw)];
  }
  function normalize(v) { var n = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / n, v[1] / n, v[2] / n]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  // column-major 4x4 view and projection matrices, as WebGL reads them
  function viewMatrix() {
    var e = eye(), f = normalize([target[0] - e[0], target[1] - e[1], target[2] - e[2]]);
    var s = normalize(cross(f, [0, 1, 0])), u = cross(s, f);
    return [s[0], u[0], -f[0], 0, s[1], u[1], -f[1], 0, s[2], u[2], -f[2], 0, -dot(s, e), -dot(u, e), dot(f, e), 1];
  }
  var FOV = 50 * Math.PI / 180;
  function projMatrix(aspect) {
    var near = radius * 0.01, far = radius * 20, t = 1 / Math.tan(FOV / 2);
    return [t / aspect, 0, 0, 0, 0, t, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
  }

  // ----- WebGL renderer
  var gl = null;
  if (opts.renderer !== "2d") {
    try { gl = canvas.getContext("webgl", {antialias: true, preserveDrawingBuffer: true}); } catch (e) { gl = null; }
  }
  var ctx2d = null, prog = null, lineProg = null;
  function shader(type, src) {
    var s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  function program(vs, fs) {
    var p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, vs)); gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }
  function buffer(data) { var b = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, b); gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW); return b; }
  if (gl) {
    try {
      prog = program(
        "attribute vec3 pos; attribute vec3 col; attribute float size; uniform mat4 view, proj; uniform float focal;" +
        "varying vec3 vcol; void main() { vec4 p = view * vec4(pos, 1.0); gl_Position = proj * p;" +
        "gl_PointSize = clamp(focal * size / max(-p.z, 1e-6), 1.5, 24.0); vcol = col; }",
        "precision mediump float; varying vec3 vcol; void main() { vec2 d = gl_PointCoord - 0.5;" +
        "if (dot(d, d) > 0.25) discard; gl_FragColor = vec4(vcol, 1.0); }");
      lineProg = program(
        "attribute vec3 pos; uniform mat4 view, proj; void main() { gl_Position = proj * view * vec4(pos, 1.0); gl_PointSize = 6.0; }",
        "precision mediump float; uniform vec3 color; void main() { gl_FragColor = vec4(color, 1.0); }");
      layers.forEach(function (l) { l.bufs = [buffer(l.pos), buffer(l.col), buffer(l.size)]; });
      var pathBuf = buffer(path);
    } catch (e) { gl = null; }
  }
  if (!gl) ctx2d = canvas.getContext("2d");
  root.setAttribute("data-renderer", gl ? "webgl" : "2d");

  function attrib(p, name, buf, n, type, normalized) {
    var loc = gl.getAttribLocation(p, name); gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.enableVertexAttribArray(loc); gl.vertexAttribPointer(loc, n, type, normalized, 0, 0);
    return loc;
  }
  function drawGL(view, proj, focal) {
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(0.12, 0.13, 0.15, 1); gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT); gl.enable(gl.DEPTH_TEST);
    gl.useProgram(prog);
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, "view"), false, view);
    gl.uniformMatrix4fv(gl.getUniformLocation(prog, "proj"), false, proj);
    gl.uniform1f(gl.getUniformLocation(prog, "focal"), focal);
    layers.forEach(function (l) {
      if (!l.on || !l.size.length) return;
      var a = [attrib(prog, "pos", l.bufs[0], 3, gl.FLOAT, false), attrib(prog, "col", l.bufs[1], 3, gl.UNSIGNED_BYTE, true),
               attrib(prog, "size", l.bufs[2], 1, gl.FLOAT, false)];
      gl.drawArrays(gl.POINTS, 0, l.size.length);
      a.forEach(function (loc) { gl.disableVertexAttribArray(loc); });
    });
    if (showPath && path.length >= 6) {
      gl.useProgram(lineProg);
      gl.uniformMatrix4fv(gl.getUniformLocation(lineProg, "view"), false, view);
      gl.uniformMatrix4fv(gl.getUniformLocation(lineProg, "proj"), false, proj);
      var loc = attrib(lineProg, "pos", pathBuf, 3, gl.FLOAT, false);
      gl.uniform3f(gl.getUniformLocation(lineProg, "color"), 1.0, 0.6, 0.1);
      gl.drawArrays(gl.LINE_STRIP, 0, path.length / 3);
      gl.uniform3f(gl.getUniformLocation(lineProg, "color"), 1.0, 1.0, 1.0);
      gl.drawArrays(gl.POINTS, 0, 1);  // the first camera
      gl.disableVertexAttribArray(loc);
    }
  }

  // ----- 2D fallback: project, sort far to near, paint discs as squares
  function project(m, p, x, y, z, w, h) {
    var vx = m[0] * x + m[4] * y + m[8] * z + m[12], vy = m[1] * x + m[5] * y + m[9] * z + m[13];
    var vz = m[2] * x + m[6] * y + m[10] * z + m[14];
    if (-vz < radius * 0.01) return null;
    return [w / 2 + p[0] * vx / -vz * w / 2, h / 2 - p[5] * vy / -vz * h / 2, -vz];
  }
  function draw2D(view, proj, focal) {
    var w = canvas.width, h = canvas.height, items = [];
    ctx2d.fillStyle = "rgb(31,33,38)"; ctx2d.fillRect(0, 0, w, h);
    layers.forEach(function (l) {
      if (!l.on) return;
      for (var i = 0; i < l.size.length; i++) {
        var q = project(view, proj, l.pos[3 * i], l.pos[3 * i + 1], l.pos[3 * i + 2], w, h);
        if (q) items.push([q[2], q[0], q[1], Math.min(24, Math.max(1.5, focal * l.size[i] / q[2])), l, i]);
      }
    });
    items.sort(function (a, b) { return b[0] - a[0]; });
    items.forEach(function (it) {
      var l = it[4], i = it[5], s = it[3];
      ctx2d.fillStyle = "rgb(" + l.col[3 * i] + "," + l.col[3 * i + 1] + "," + l.col[3 * i + 2] + ")";
      ctx2d.fillRect(it[1] - s / 2, it[2] - s / 2, s, s);
    });
    if (showPath && path.length >= 6) {
      ctx2d.strokeStyle = "rgb(255,153,26)"; ctx2d.lineWidth = 2; ctx2d.beginPath();
      for (var k = 0; k < path.length / 3; k++) {
        var q = project(view, proj, path[3 * k], path[3 * k + 1], path[3 * k + 2], w, h);
        if (q) ctx2d.lineTo(q[0], q[1]);
      }
      ctx2d.stroke();
    }
  }

  var frames = 0;
  function draw() {
    var rect = canvas.getBoundingClientRect(), ratio = window.devicePixelRatio || 1;
    var w = Math.max(1, Math.round(rect.width * ratio)), h = Math.max(1, Math.round(rect.height * ratio));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    var view = viewMatrix(), proj = projMatrix(w / h), focal = h / 2 / Math.tan(FOV / 2);
    if (gl) drawGL(view, proj, focal); else draw2D(view, proj, focal);
    frames++;
    root.setAttribute("data-frames", String(frames));
  }

  // ----- mouse: drag orbits, shift-drag (or right button) pans, wheel zooms
  var drag = null;
  canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
  canvas.addEventListener("mousedown", function (e) { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; });
  window.addEventListener("mouseup", function () { drag = null; });
  window.addEventListener("mousemove", function (e) {
    if (!drag) return;
    var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      var v = viewMatrix(), k = dist * 0.002;
      for (var i = 0; i < 3; i++) target[i] += -dx * k * v[4 * i] + dy * k * v[4 * i + 1];
    } else {
      yaw -= dx * 0.01; pitch = Math.max(-1.5, Math.min(1.5, pitch + dy * 0.01));
    }
    requestAnimationFrame(draw);
  });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault(); dist *= Math.exp(e.deltaY * 0.001); requestAnimationFrame(draw);
  }, {passive: false});
  window.addEventListener("resize", function () { requestAnimationFrame(draw); });
  draw();
})();
