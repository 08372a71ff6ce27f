// The Imp-ACT teleop page (docs/teleop.md, "The WebXR page"): on a headset, an immersive-ar
// passthrough session (immersive-vr where there is no passthrough) that streams the controller's
// grip pose and buttons every XR frame to /ws/pose and draws what /ws/feed sends: the F_ext arrow
// at the TCP, the below / within / above force gauge, the stiffness ellipsoid at the hand, the
// wrist-camera panel, and a haptic pulse that grows with the force above the band. On a desktop
// without WebXR it is the 2D view of the same feed (it never streams a pose there).
//
// For tests and the bench, `window.__impact` exposes counters (messages sent, frames shown, fps,
// haptic pulses); nothing reads them in normal use.

import { drawForceView, drawGauge, drawLines, GAUGE_COLORS } from "./draw.js";
import { add, Renderer, scale, unit } from "./gl.js";

const params = new URLSearchParams(location.search);
const TOKEN = params.get("token") || "";
const HAND = params.get("hand") === "left" ? "left" : "right";
const HOLD_MS = 1500; // thumbstick held this long: a calibration point instead of a panel toggle
const HAPTIC_PERIOD_MS = 100; // one pulse every 100 ms while above the band
const HAPTIC_MS = 80;
const SENT_LOG = 8192;
const wsUrl = (path) =>
  `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${path}?token=${encodeURIComponent(TOKEN)}`;
const $ = (id) => document.getElementById(id);

const stats = {
  sent: [], // [stamp (s), trigger] of the last SENT_LOG pose messages
  sentCount: 0,
  skipped: 0, // XR frames whose message was not sent (socket not open or backed up)
  feeds: 0,
  frames: 0, // camera frames shown
  fps: 0,
  frameLatencyMs: [], // server send -> shown, last 200
  haptics: [], // {t, intensity, kind} of the last 200 pulses
  hapticCount: 0,
  panelVisible: true,
  xrMode: null,
  poseOpen: false,
  feedOpen: false,
  calibrations: 0,
  frameSize: null, // [width, height] of the last frame shown
  feed: null, // the last feed message
  lastError: "",
};
window.__impact = stats;

const app = {
  feed: null,
  feedAt: 0,
  panelVisible: true,
  feedWs: null,
  poseWs: null,
  session: null,
  refSpace: null,
  gl: null,
  renderer: null,
  mode: null,
  hudDirty: true,
  hudAt: 0,
  cameraDirty: false,
  bitmap: null,
  frameTimes: [],
  decoding: false,
  pendingFrame: null,
  lastPulse: 0,
  stick: { down: false, since: 0, calibrated: false },
  panelPose: null,
  hand: null,
};

// ---------------------------------------------------------------- the feed (server -> page)

function connectFeed(delay = 500) {
  const ws = new WebSocket(wsUrl("/ws/feed"));
  ws.binaryType = "arraybuffer";
  app.feedWs = ws;
  ws.onopen = () => {
    stats.feedOpen = true;
    delay = 500;
    sendControl({ type: "panel", visible: app.panelVisible });
    setLink();
  };
  ws.onclose = () => {
    stats.feedOpen = false;
    setLink();
    setTimeout(() => connectFeed(Math.min(delay * 2, 5000)), delay);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onFeed(JSON.parse(ev.data));
    else onFrame(ev.data);
  };
}

function sendControl(msg) {
  if (app.feedWs && app.feedWs.readyState === WebSocket.OPEN) app.feedWs.send(JSON.stringify(msg));
}

function onFeed(msg) {
  if (msg.type !== "feed") return;
  app.feed = stats.feed = msg;
  app.feedAt = performance.now();
  app.hudDirty = true;
  stats.feeds += 1;
  if (!app.session) requestAnimationFrame(draw2d); // in a session the headset shows the HUD instead
}

function onFrame(buf) {
  const head = new DataView(buf, 0, 24);
  const magic = String.fromCharCode(head.getUint8(0), head.getUint8(1), head.getUint8(2), head.getUint8(3));
  if (magic !== "IMJ1") return;
  app.pendingFrame = { sent: head.getFloat64(16, true), blob: new Blob([new Uint8Array(buf, 24)], { type: "image/jpeg" }) };
  if (!app.decoding) decodeNext();
}

async function decodeNext() {
  const next = app.pendingFrame;
  if (!next) return;
  app.pendingFrame = null;
  app.decoding = true;
  try {
    const bitmap = await createImageBitmap(next.blob);
    if (app.bitmap) app.bitmap.close();
    app.bitmap = bitmap;
    app.cameraDirty = true;
    const now = performance.now();
    app.frameTimes.push(now);
    while (app.frameTimes.length && now - app.frameTimes[0] > 1000) app.frameTimes.shift();
    stats.fps = app.frameTimes.length;
    stats.frames += 1;
    stats.frameSize = [bitmap.width, bitmap.height];
    stats.frameLatencyMs.push(Date.now() - next.sent * 1000);
    if (stats.frameLatencyMs.length > 200) stats.frameLatencyMs.shift();
    if (app.panelVisible && !app.session) {
      const c = $("camera-panel");
      c.getContext("2d").drawImage(bitmap, 0, 0, c.width, c.height);
    }
    $("camera-fps").textContent = `${stats.fps} fps`;
  } catch (err) {
    stats.lastError = `frame: ${err}`;
  } finally {
    app.decoding = false;
    if (app.pendingFrame) decodeNext();
  }
}

function setPanel(visible) {
  app.panelVisible = stats.panelVisible = visible;
  $("camera-panel").dataset.visible = String(visible);
  $("panel-toggle").textContent = visible ? "hide" : "show";
  if (!visible) {
    app.frameTimes = [];
    stats.fps = 0;
    $("camera-fps").textContent = "off";
  }
  sendControl({ type: "panel", visible });
}

// ---------------------------------------------------------------- the 2D view

function setLink() {
  const el = $("link");
  const fresh = app.feed && performance.now() - app.feedAt < 1000;
  el.textContent = !stats.feedOpen ? "disconnected" : fresh ? "connected" : "no feed from the teleop node";
  el.className = `pill ${!stats.feedOpen ? "alert" : fresh ? "ok" : "warn"}`;
}

function draw2d() {
  const f = app.feed;
  setLink();
  if (!f) return;
  const g = f.gauge;
  const gauge = $("gauge");
  gauge.dataset.state = g.state;
  drawGauge(gauge.getContext("2d"), gauge.width, gauge.height, g);
  $("force-value").textContent = `${g.force.toFixed(1)} N`;
  $("band").textContent = `${g.low} - ${g.high} N`;
  $("gauge-state").textContent = g.state;
  $("gauge-state").style.color = GAUGE_COLORS[g.state];
  $("haptic").textContent = f.haptic.toFixed(2);
  const fv = $("force-view");
  drawForceView(fv.getContext("2d"), fv.width, fv.height, f);
  $("k-st").textContent = f.k_st == null ? "k_st --" : `k_st ${f.k_st.toFixed(0)} N/m`;
  $("status").textContent = f.status.lines.map(([t]) => t).join("\n");
  const c = f.calibration;
  $("calibration").textContent = c.calibrated
    ? `${c.points} point(s), residual ${(1000 * c.residual).toFixed(1)} mm`
    : "not calibrated (the arrow is drawn at the hand)";
}

setInterval(setLink, 500);

// ---------------------------------------------------------------- WebXR

async function setupButtons() {
  const xr = navigator.xr;
  const note = $("xr-note");
  if (!xr) {
    note.textContent = "No WebXR here: this is the 2D view. Open this address in the headset's browser to teleoperate.";
    return;
  }
  const [ar, vr] = await Promise.all([
    xr.isSessionSupported("immersive-ar").catch(() => false),
    xr.isSessionSupported("immersive-vr").catch(() => false),
  ]);
  $("enter-ar").hidden = !ar;
  $("enter-vr").hidden = !vr;
  note.textContent = ar || vr
    ? "Put the headset on and enter: passthrough AR where the headset has it, VR otherwise."
    : "This browser has WebXR but no immersive session: this is the 2D view.";
  $("enter-ar").onclick = () => startSession("immersive-ar");
  $("enter-vr").onclick = () => startSession("immersive-vr");
}

function connectPose() {
  const ws = new WebSocket(wsUrl("/ws/pose"));
  app.poseWs = ws;
  ws.onopen = () => { stats.poseOpen = true; };
  ws.onclose = () => {
    stats.poseOpen = false;
    if (app.session && app.poseWs === ws) setTimeout(connectPose, 500);
  };
}

async function startSession(mode) {
  if (app.session) return;
  try {
    const session = await navigator.xr.requestSession(mode, { requiredFeatures: ["local-floor"] });
    const canvas = $("xr-canvas");
    const gl = canvas.getContext("webgl", { xrCompatible: true, alpha: true, antialias: true });
    if (gl.makeXRCompatible) await gl.makeXRCompatible();
    session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl) });
    app.refSpace = await session.requestReferenceSpace("local-floor");
    app.session = session;
    app.gl = gl;
    app.renderer = new Renderer(gl);
    app.mode = stats.xrMode = mode;
    app.hudDirty = true;
    app.cameraDirty = true;
    session.addEventListener("end", endSession);
    connectPose();
    $("xr-state").textContent = mode === "immersive-ar" ? "AR session (passthrough)" : "VR session";
    $("xr-state").className = "pill ok";
    session.requestAnimationFrame(onXRFrame);
  } catch (err) {
    stats.lastError = `XR session: ${err}`;
    $("xr-note").textContent = `Could not start ${mode}: ${err}`;
  }
}

function endSession() {
  app.session = null;
  app.mode = stats.xrMode = null;
  app.renderer = null;
  app.panelPose = null;
  const ws = app.poseWs;
  app.poseWs = null;
  if (ws) ws.close();
  $("xr-state").textContent = "no XR session";
  $("xr-state").className = "pill";
}

function pickSource(session) {
  let best = null;
  for (const s of session.inputSources) {
    if (!s.gamepad || !s.gripSpace) continue;
    if (s.handedness === HAND) return s;
    best = best || s;
  }
  return best;
}

const pressed = (gp, i) => !!(gp.buttons[i] && gp.buttons[i].pressed);

function sendPose(stamp, pose, gp, tracked) {
  const ws = app.poseWs;
  if (!ws || ws.readyState !== WebSocket.OPEN || ws.bufferedAmount > 4096) {
    stats.skipped += 1;
    return;
  }
  const p = pose.transform.position, o = pose.transform.orientation;
  const trigger = Math.min(Math.max(gp.buttons[0] ? gp.buttons[0].value : 0, 0), 1);
  ws.send(JSON.stringify({
    v: 1,
    stamp,
    position: [p.x, p.y, p.z],
    orientation: [o.x, o.y, o.z, o.w],
    clutch: tracked && pressed(gp, 1),
    trigger,
    retain: pressed(gp, 4),
    discard: pressed(gp, 5),
  }));
  stats.sent.push([stamp, trigger]);
  if (stats.sent.length > SENT_LOG) stats.sent.shift();
  stats.sentCount += 1;
}

function pulse(gp, intensity, ms, kind, now) {
  const act = gp.hapticActuators && gp.hapticActuators[0];
  if (act && act.pulse) act.pulse(intensity, ms);
  else if (gp.vibrationActuator && gp.vibrationActuator.playEffect) {
    gp.vibrationActuator.playEffect("dual-rumble", { duration: ms, strongMagnitude: intensity, weakMagnitude: intensity });
  } else return;
  stats.haptics.push({ t: now, intensity, kind });
  if (stats.haptics.length > 200) stats.haptics.shift();
  if (kind === "force") stats.hapticCount += 1;
}

function onStick(gp, now, viewer, rayPose) {
  const down = pressed(gp, 3), s = app.stick;
  if (down && !s.down) { s.since = now; s.calibrated = false; }
  if (down && !s.calibrated && now - s.since >= HOLD_MS && rayPose) {
    const p = rayPose.transform.position;
    sendControl({ type: "calibrate", position: [p.x, p.y, p.z] });
    stats.calibrations += 1;
    s.calibrated = true;
    pulse(gp, 0.6, 150, "calibrate", now);
  }
  if (!down && s.down && !s.calibrated) {
    setPanel(!app.panelVisible);
    app.panelPose = null;
  }
  s.down = down;
  if (app.panelVisible && !app.panelPose && viewer) {
    const m = viewer.transform.matrix;
    const fwd = unit([-m[8], 0, -m[10]]), left = unit([-fwd[2], 0, fwd[0]]);
    const head = [m[12], m[13], m[14]];
    app.panelPose = add(add(head, scale(fwd, 0.6)), add(scale(left, 0.18), [0, -0.12, 0]));
  }
}

const hud = document.createElement("canvas");
hud.width = 512;
hud.height = 300;

function drawHud() {
  const ctx = hud.getContext("2d");
  ctx.fillStyle = "rgba(13,15,18,0.85)";
  ctx.fillRect(0, 0, hud.width, hud.height);
  const f = app.feed;
  if (!f) {
    drawLines(ctx, 12, 12, [["waiting for the teleop node...", "warn"]], 22);
    return;
  }
  drawGauge(ctx, hud.width, 110, f.gauge);
  drawLines(ctx, 10, 120, f.status.lines.slice(1, 7).map(([t, s]) => [t.slice(0, 52), s]), 16);
}

function onXRFrame(time, frame) {
  const session = frame.session;
  session.requestAnimationFrame(onXRFrame);
  const now = performance.now();
  const stamp = (performance.timeOrigin + now) / 1000;
  const viewer = frame.getViewerPose(app.refSpace);
  const src = pickSource(session);
  let handPos = null;
  if (src) {
    const gp = src.gamepad;
    const grip = frame.getPose(src.gripSpace, app.refSpace);
    const ray = src.targetRaySpace ? frame.getPose(src.targetRaySpace, app.refSpace) : null;
    if (grip) {
      const tracked = !grip.emulatedPosition;
      app.hand = grip;
      sendPose(stamp, grip, gp, tracked);
      const p = grip.transform.position;
      handPos = [p.x, p.y, p.z];
    } else if (app.hand) {
      sendPose(stamp, app.hand, gp, false); // tracking lost: the same pose, clutch released
    }
    onStick(gp, now, viewer, ray);
    const f = app.feed;
    if (f && f.haptic > 0 && now - app.lastPulse >= HAPTIC_PERIOD_MS && now - app.feedAt < 500) {
      app.lastPulse = now;
      pulse(gp, f.haptic, HAPTIC_MS, "force", now);
    }
  }
  render(frame, viewer, handPos, now);
}

function render(frame, viewer, handPos, now) {
  const gl = app.gl, layer = frame.session.renderState.baseLayer;
  gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
  if (app.mode === "immersive-ar") gl.clearColor(0, 0, 0, 0);
  else gl.clearColor(0.08, 0.09, 0.1, 1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  if (!viewer) return;
  const r = app.renderer, f = app.feed;
  if (app.hudDirty && now - app.hudAt > 66) {
    drawHud();
    r.texture("hud", hud);
    app.hudDirty = false;
    app.hudAt = now;
  }
  if (app.cameraDirty && app.bitmap) {
    r.texture("camera", app.bitmap);
    app.cameraDirty = false;
  }
  const m = viewer.transform.matrix, eye = [m[12], m[13], m[14]];
  for (const view of viewer.views) {
    const vp = layer.getViewport(view);
    gl.viewport(vp.x, vp.y, vp.width, vp.height);
    r.begin(view);
    if (f && handPos) {
      const origin = f.tcp_xr || handPos;
      const color = hexColor(GAUGE_COLORS[f.gauge.state], 1.0);
      r.arrowFrom(origin, scale(f.force_xr, 0.01), 0.004, color);
      if (f.ellipsoid) r.ellipsoid(handPos, f.ellipsoid.axes_xr, f.ellipsoid.radii, [0.69, 0.49, 1.0, 0.35]);
      r.panel("hud", add(handPos, [0, 0.16, 0]), eye, 0.2, 0.117);
    }
    if (app.panelVisible && app.panelPose && app.bitmap) r.panel("camera", app.panelPose, eye, 0.32, 0.24);
  }
}

function hexColor(hex, alpha) {
  const n = parseInt(hex.slice(1), 16);
  return [((n >> 16) & 255) / 255, ((n >> 8) & 255) / 255, (n & 255) / 255, alpha];
}

// ---------------------------------------------------------------- start

$("panel-toggle").onclick = () => setPanel(!app.panelVisible);
$("calibration-reset").onclick = () => sendControl({ type: "calibrate", reset: true });
document.addEventListener("keydown", (ev) => { if (ev.key === "c" && !app.session) setPanel(!app.panelVisible); });
connectFeed();
setupButtons();
