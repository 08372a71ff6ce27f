// A scripted WebXR runtime for browser tests and `impact bench teleop`: replaces navigator.xr
// (and XRWebGLLayer) with one immersive session whose right controller plays poses and buttons
// that the test sets, at a fixed frame rate. Never served to a headset: the test or bench injects
// it before the page loads (playwright's add_init_script).
//
//   __xrShim.set({position: [x, y, z], orientation: [x, y, z, w], trigger: 0.3,
//                 squeeze: true, thumbstick: false, a: false, b: false})
//   __xrShim.moveTo([x, y, z], seconds)   // linear motion of the controller, from where it is, over
//                                          // seconds * fps XR frames (frames, not wall time: a
//                                          // starved browser moves slower, never in jumps)
//   __xrShim.busy()                        // true while a motion plays
//   __xrShim.sweepTrigger(n)               // trigger = (frame % n) / n on every frame (0: stop), so each
//                                          // message's gripper command names it (the bench's latency probe)
//   __xrShim.pulses                        // [{intensity, duration, t}] haptic pulses the page fired
//   __xrShim.frames                        // XR frames run so far
//
// Options (window.__xrShimOptions before load): {fps: 72, modes: ["immersive-ar", "immersive-vr"]}.
(() => {
  const opts = Object.assign({ fps: 72, modes: ["immersive-ar", "immersive-vr"] }, window.__xrShimOptions || {});
  const hand = { position: [0.2, 1.1, -0.3], orientation: [0, 0, 0, 1], trigger: 0, squeeze: false, thumbstick: false, a: false, b: false };
  const head = { position: [0, 1.6, 0], orientation: [0, 0, 0, 1] };
  let motion = null;
  let sweep = 0;

  function matrix(p, q) {
    const [x, y, z, w] = q;
    return new Float32Array([
      1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w), 0,
      2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w), 0,
      2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y), 0,
      p[0], p[1], p[2], 1,
    ]);
  }
  function invert(p, q) {
    const qi = [-q[0], -q[1], -q[2], q[3]];
    const m = matrix([0, 0, 0], qi);
    const t = [0, 1, 2].map((r) => -(m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2]));
    m[12] = t[0]; m[13] = t[1]; m[14] = t[2];
    return m;
  }
  function transform(p, q) {
    return {
      position: { x: p[0], y: p[1], z: p[2], w: 1 },
      orientation: { x: q[0], y: q[1], z: q[2], w: q[3] },
      matrix: matrix(p, q),
      inverse: { matrix: invert(p, q) },
    };
  }
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), m = new Float32Array(16);
    m[0] = f / aspect; m[5] = f; m[10] = (far + near) / (near - far); m[11] = -1; m[14] = (2 * far * near) / (near - far);
    return m;
  }

  const gripSpace = { kind: "grip" }, raySpace = { kind: "ray" }, refSpace = { kind: "local-floor" };
  const buttons = [0, 1, 2, 3, 4, 5].map(() => ({ pressed: false, touched: false, value: 0 }));
  const pulses = [];
  const actuator = { type: "vibration", pulse(intensity, duration) { pulses.push({ intensity, duration, t: performance.now() }); return Promise.resolve(true); } };
  const gamepad = { mapping: "xr-standard", buttons, axes: [0, 0, 0, 0], hapticActuators: [actuator], connected: true };
  const source = { handedness: "right", targetRayMode: "tracked-pointer", gripSpace, targetRaySpace: raySpace, gamepad, profiles: ["oculus-touch-v3"] };

  function syncButtons() {
    const set = (i, on, value) => { buttons[i].pressed = !!on; buttons[i].touched = !!on; buttons[i].value = value == null ? (on ? 1 : 0) : value; };
    set(0, hand.trigger > 0.05, hand.trigger);
    set(1, hand.squeeze);
    set(3, hand.thumbstick);
    set(4, hand.a);
    set(5, hand.b);
  }

  class Session extends EventTarget {
    constructor(mode) {
      super();
      this.mode = mode;
      this.inputSources = [source];
      this.renderState = { baseLayer: null };
      this.environmentBlendMode = mode === "immersive-ar" ? "alpha-blend" : "opaque";
      this.callbacks = new Map();
      this.nextId = 1;
      this.ended = false;
      this.timer = setInterval(() => this.tick(), 1000 / opts.fps);
    }
    updateRenderState(s) { Object.assign(this.renderState, s); }
    requestReferenceSpace() { return Promise.resolve(refSpace); }
    requestAnimationFrame(cb) { const id = this.nextId++; this.callbacks.set(id, cb); return id; }
    cancelAnimationFrame(id) { this.callbacks.delete(id); }
    end() {
      if (this.ended) return Promise.resolve();
      this.ended = true;
      clearInterval(this.timer);
      this.dispatchEvent(new Event("end"));
      return Promise.resolve();
    }
    tick() {
      const now = performance.now();
      if (motion) {
        motion.k += 1;
        const a = Math.min(motion.k / motion.n, 1);
        hand.position = motion.from.map((v, i) => v + a * (motion.to[i] - v));
        if (a >= 1) motion = null;
      }
      if (sweep > 0) hand.trigger = (shim.frames % sweep) / sweep;
      syncButtons();
      const cbs = this.callbacks;
      this.callbacks = new Map();
      const frame = new Frame(this);
      shim.frames += 1;
      for (const cb of cbs.values()) cb(now, frame);
    }
  }

  class Frame {
    constructor(session) { this.session = session; }
    getViewerPose() {
      const view = (eye, dx) => ({
        eye,
        projectionMatrix: perspective(1.6, 1.0, 0.05, 50),
        transform: transform([head.position[0] + dx, head.position[1], head.position[2]], head.orientation),
      });
      return { transform: transform(head.position, head.orientation), views: [view("left", -0.032), view("right", 0.032)], emulatedPosition: false };
    }
    getPose(space) {
      if (space === gripSpace) return { transform: transform(hand.position, hand.orientation), emulatedPosition: false };
      if (space === raySpace) {
        return { transform: transform([hand.position[0], hand.position[1], hand.position[2] - 0.05], hand.orientation), emulatedPosition: false };
      }
      return null;
    }
  }

  class Layer {
    constructor(session, gl) {
      this.session = session;
      this.context = gl;
      this.framebuffer = null;
      this.framebufferWidth = gl.canvas.width;
      this.framebufferHeight = gl.canvas.height;
    }
    getViewport(view) {
      const w = this.framebufferWidth / 2, h = this.framebufferHeight;
      return { x: view.eye === "left" ? 0 : w, y: 0, width: w, height: h };
    }
  }

  const shim = {
    frames: 0,
    pulses,
    session: null,
    set(s) { Object.assign(hand, s); motion = null; },
    moveTo(to, seconds) { motion = { from: hand.position.slice(), to: to.slice(), k: 0, n: Math.max(Math.round(seconds * opts.fps), 1) }; },
    busy() { return motion !== null; },
    sweepTrigger(n) { sweep = n; },
    hand,
  };
  window.__xrShim = shim;
  window.XRWebGLLayer = Layer;
  // the browser's own makeXRCompatible waits for a real XR device: this runtime needs none
  for (const C of [window.WebGLRenderingContext, window.WebGL2RenderingContext]) {
    if (C) C.prototype.makeXRCompatible = function () { return Promise.resolve(); };
  }
  const xr = {
    isSessionSupported: (mode) => Promise.resolve(opts.modes.includes(mode)),
    requestSession: (mode) => {
      if (!opts.modes.includes(mode)) return Promise.reject(new DOMException(`${mode} not supported`, "NotSupportedError"));
      shim.session = new Session(mode);
      return Promise.resolve(shim.session);
    },
    addEventListener() {},
  };
  Object.defineProperty(navigator, "xr", { value: xr, configurable: true });
})();
