// A small WebGL renderer for the headset: lit meshes (the F_ext arrow, the stiffness ellipsoid)
// and textured quads (the HUD with the gauge, the wrist-camera panel). Plain WebGL 1, no
// libraries. Matrices are column-major Float32Array(16), as WebXR gives them.

const MESH_VS = `
attribute vec3 a_pos; attribute vec3 a_normal;
uniform mat4 u_proj, u_view, u_model; uniform mat3 u_normal;
varying vec3 v_normal;
void main() { v_normal = normalize(u_normal * a_normal); gl_Position = u_proj * u_view * u_model * vec4(a_pos, 1.0); }`;
const MESH_FS = `
precision mediump float; uniform vec4 u_color; varying vec3 v_normal;
void main() {
  float light = 0.45 + 0.55 * max(dot(normalize(v_normal), normalize(vec3(0.3, 1.0, 0.5))), 0.0);
  gl_FragColor = vec4(u_color.rgb * light, u_color.a);
}`;
const QUAD_VS = `
attribute vec3 a_pos; attribute vec2 a_uv;
uniform mat4 u_proj, u_view, u_model; varying vec2 v_uv;
void main() { v_uv = a_uv; gl_Position = u_proj * u_view * u_model * vec4(a_pos, 1.0); }`;
const QUAD_FS = `
precision mediump float; uniform sampler2D u_tex; uniform float u_alpha; varying vec2 v_uv;
void main() { vec4 c = texture2D(u_tex, v_uv); gl_FragColor = vec4(c.rgb, c.a * u_alpha); }`;

// ---------------------------------------------------------------- math

export function mat4() {
  const m = new Float32Array(16);
  m[0] = m[5] = m[10] = m[15] = 1;
  return m;
}

// Model matrix from three basis columns (scaled) and a translation.
export function basis(x, y, z, t) {
  const m = mat4();
  m.set([x[0], x[1], x[2], 0, y[0], y[1], y[2], 0, z[0], z[1], z[2], 0, t[0], t[1], t[2], 1]);
  return m;
}

export const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
export const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
export const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
export const norm = (a) => Math.hypot(a[0], a[1], a[2]);
export const unit = (a) => { const n = norm(a); return n > 1e-9 ? scale(a, 1 / n) : [0, 0, 0]; };

// Any unit vector orthogonal to unit `d`.
function orthogonal(d) {
  const h = Math.abs(d[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
  return unit(cross(d, h));
}

function normal3(x, y, z) {
  return new Float32Array([x[0], x[1], x[2], y[0], y[1], y[2], z[0], z[1], z[2]]);
}

// ---------------------------------------------------------------- meshes

function sphere(n = 16) {
  const pos = [], idx = [];
  for (let i = 0; i <= n; i++) {
    const th = (Math.PI * i) / n;
    for (let j = 0; j <= 2 * n; j++) {
      const ph = (Math.PI * j) / n;
      pos.push(Math.sin(th) * Math.cos(ph), Math.cos(th), Math.sin(th) * Math.sin(ph));
    }
  }
  const row = 2 * n + 1;
  for (let i = 0; i < n; i++) for (let j = 0; j < 2 * n; j++) {
    const a = i * row + j, b = a + row;
    idx.push(a, b, a + 1, a + 1, b, b + 1);
  }
  return { pos, normal: pos.slice(), idx };
}

// An arrow along +y from 0 to 1: a shaft of radius 1 up to 0.75, a cone of radius 2.2 above.
function arrowMesh(n = 16) {
  const pos = [], normal = [], idx = [];
  const ring = (y, r, ny) => {
    const start = pos.length / 3;
    for (let j = 0; j <= n; j++) {
      const ph = (2 * Math.PI * j) / n, c = Math.cos(ph), s = Math.sin(ph);
      pos.push(r * c, y, r * s);
      normal.push(c, ny, s);
    }
    return start;
  };
  const strip = (a, b) => { for (let j = 0; j < n; j++) idx.push(a + j, b + j, a + j + 1, a + j + 1, b + j, b + j + 1); };
  strip(ring(0, 1, 0), ring(0.75, 1, 0));
  strip(ring(0.75, 2.2, 0.5), ring(1.0, 0.0, 0.5));
  return { pos, normal, idx };
}

function quadMesh() {
  return { pos: [-0.5, -0.5, 0, 0.5, -0.5, 0, 0.5, 0.5, 0, -0.5, 0.5, 0], uv: [0, 1, 1, 1, 1, 0, 0, 0], idx: [0, 1, 2, 0, 2, 3] };
}

// ---------------------------------------------------------------- renderer

export class Renderer {
  constructor(gl) {
    this.gl = gl;
    this.mesh = this._program(MESH_VS, MESH_FS);
    this.quad = this._program(QUAD_VS, QUAD_FS);
    this.sphere = this._buffers(sphere(), false);
    this.arrow = this._buffers(arrowMesh(), false);
    this.plane = this._buffers(quadMesh(), true);
    this.textures = new Map();
  }

  _program(vs, fs) {
    const gl = this.gl;
    const compile = (type, src) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    };
    const p = gl.createProgram();
    gl.attachShader(p, compile(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, compile(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    const loc = (name) => gl.getUniformLocation(p, name);
    return { p, loc, attr: (name) => gl.getAttribLocation(p, name) };
  }

  _buffers(m, textured) {
    const gl = this.gl;
    const make = (data, target, Type) => {
      const b = gl.createBuffer();
      gl.bindBuffer(target, b);
      gl.bufferData(target, new Type(data), gl.STATIC_DRAW);
      return b;
    };
    return {
      pos: make(m.pos, gl.ARRAY_BUFFER, Float32Array),
      extra: make(textured ? m.uv : m.normal, gl.ARRAY_BUFFER, Float32Array),
      idx: make(m.idx, gl.ELEMENT_ARRAY_BUFFER, Uint16Array),
      count: m.idx.length,
      extraSize: textured ? 2 : 3,
    };
  }

  _bind(prog, buf, extraName) {
    const gl = this.gl;
    gl.useProgram(prog.p);
    const a = prog.attr("a_pos"), b = prog.attr(extraName);
    gl.bindBuffer(gl.ARRAY_BUFFER, buf.pos);
    gl.enableVertexAttribArray(a);
    gl.vertexAttribPointer(a, 3, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ARRAY_BUFFER, buf.extra);
    gl.enableVertexAttribArray(b);
    gl.vertexAttribPointer(b, buf.extraSize, gl.FLOAT, false, 0, 0);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buf.idx);
  }

  begin(view) {
    this.proj = view.projectionMatrix;
    this.view = view.transform.inverse.matrix;
    const gl = this.gl;
    gl.enable(gl.DEPTH_TEST);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
  }

  _draw(prog, buf, extraName, model) {
    const gl = this.gl;
    this._bind(prog, buf, extraName);
    gl.uniformMatrix4fv(prog.loc("u_proj"), false, this.proj);
    gl.uniformMatrix4fv(prog.loc("u_view"), false, this.view);
    gl.uniformMatrix4fv(prog.loc("u_model"), false, model);
    return prog;
  }

  // The stiffness ellipsoid: rows of `axes` are unit axes, `radii` the semi-axes (m).
  ellipsoid(center, axes, radii, color) {
    const gl = this.gl;
    const r = radii.map((x) => Math.max(x, 1e-3));
    const model = basis(scale(axes[0], r[0]), scale(axes[1], r[1]), scale(axes[2], r[2]), center);
    const prog = this._draw(this.mesh, this.sphere, "a_normal", model);
    gl.uniformMatrix3fv(prog.loc("u_normal"), false, normal3(scale(axes[0], 1 / r[0]), scale(axes[1], 1 / r[1]), scale(axes[2], 1 / r[2])));
    gl.uniform4fv(prog.loc("u_color"), color);
    gl.depthMask(false);
    gl.drawElements(gl.TRIANGLES, this.sphere.count, gl.UNSIGNED_SHORT, 0);
    gl.depthMask(true);
  }

  // An arrow from `origin` along `vector` (m); `radius` of its shaft.
  arrowFrom(origin, vector, radius, color) {
    const gl = this.gl;
    const len = norm(vector);
    if (len < 1e-4) return;
    const y = unit(vector), x = orthogonal(y), z = cross(x, y);
    const model = basis(scale(x, radius), scale(y, len), scale(z, radius), origin);
    const prog = this._draw(this.mesh, this.arrow, "a_normal", model);
    gl.uniformMatrix3fv(prog.loc("u_normal"), false, normal3(x, y, z));
    gl.uniform4fv(prog.loc("u_color"), color);
    gl.drawElements(gl.TRIANGLES, this.arrow.count, gl.UNSIGNED_SHORT, 0);
  }

  // Upload (or refresh) a texture from a canvas or an ImageBitmap under `name`.
  texture(name, source) {
    const gl = this.gl;
    let t = this.textures.get(name);
    if (!t) {
      t = gl.createTexture();
      this.textures.set(name, t);
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    }
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, source);
  }

  // A textured quad `w` x `h` (m) at `center` facing `eye` (a billboard, upright).
  panel(name, center, eye, w, h, alpha = 1.0) {
    const gl = this.gl;
    const t = this.textures.get(name);
    if (!t) return;
    let z = sub(eye, center);
    z = unit([z[0], 0, z[2]]);
    if (norm(z) < 0.5) z = [0, 0, 1];
    const x = unit(cross([0, 1, 0], z)), y = cross(z, x);
    const model = basis(scale(x, w), scale(y, h), z, center);
    const prog = this._draw(this.quad, this.plane, "a_uv", model);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.uniform1i(prog.loc("u_tex"), 0);
    gl.uniform1f(prog.loc("u_alpha"), alpha);
    gl.drawElements(gl.TRIANGLES, this.plane.count, gl.UNSIGNED_SHORT, 0);
  }
}
