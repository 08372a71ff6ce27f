// 2D drawing shared by the desktop view and the headset's HUD texture: the paper's force gauge
// (below / within / above a band), the force arrow and stiffness ellipsoid as side and top views,
// and the status lines. Canvas 2D only.

export const GAUGE_COLORS = { below: "#3d8bfd", within: "#2fbf5b", above: "#e5484d", none: "#6b7280" };
const STYLE_COLORS = { "": "#e6e6e6", title: "#ffffff", ok: "#5fd38a", warn: "#f5c451", alert: "#ff7b7b" };

// The gauge's scale runs from 0 to one band width (at least half the top) above the band.
export function gaugeMax(low, high) {
  return high + Math.max(high - low, 0.5 * high);
}

export function drawGauge(ctx, w, h, gauge) {
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#0d0f12";
  ctx.fillRect(0, 0, w, h);
  if (!gauge) return;
  const { force, low, high, state } = gauge;
  const top = gaugeMax(low, high);
  const pad = 12, barY = h * 0.38, barH = h * 0.3, barW = w - 2 * pad;
  const x = (f) => pad + (barW * Math.min(Math.max(f, 0), top)) / top;
  const zones = [["below", 0, low], ["within", low, high], ["above", high, top]];
  for (const [name, a, b] of zones) {
    ctx.globalAlpha = name === state ? 1.0 : 0.35;
    ctx.fillStyle = GAUGE_COLORS[name];
    ctx.fillRect(x(a), barY, x(b) - x(a), barH);
  }
  ctx.globalAlpha = 1.0;
  const mx = x(force);
  ctx.fillStyle = "#ffffff";
  ctx.fillRect(mx - 3, barY - h * 0.12, 6, barH + h * 0.24);
  ctx.font = `bold ${Math.round(h * 0.26)}px system-ui, sans-serif`;
  ctx.textBaseline = "top";
  ctx.fillStyle = GAUGE_COLORS[state] || GAUGE_COLORS.none;
  ctx.fillText(`${state.toUpperCase()}  ${force.toFixed(1)} N`, pad, 4);
  ctx.font = `${Math.round(h * 0.16)}px system-ui, sans-serif`;
  ctx.fillStyle = "#c8ccd2";
  ctx.textBaseline = "alphabetic";
  ctx.fillText(`${low.toFixed(0)} N`, x(low) - 10, h - 6);
  ctx.fillText(`${high.toFixed(0)} N`, x(high) - 10, h - 6);
}

// Orthographic outline of an ellipsoid (rows of `axes` = unit axes, `radii` semi-axes) on the
// plane of coordinates (i, j): the 2x2 block of its shape matrix S = U diag(r^2) U^T.
function ellipseOf(ell, i, j) {
  const s = [[0, 0], [0, 0]];
  const idx = [i, j];
  for (let k = 0; k < 3; k++) {
    const r2 = ell.radii[k] * ell.radii[k];
    for (let a = 0; a < 2; a++) for (let b = 0; b < 2; b++) s[a][b] += r2 * ell.axes[k][idx[a]] * ell.axes[k][idx[b]];
  }
  const tr = s[0][0] + s[1][1], det = s[0][0] * s[1][1] - s[0][1] * s[1][0];
  const disc = Math.sqrt(Math.max(tr * tr / 4 - det, 0));
  const l1 = tr / 2 + disc, l2 = Math.max(tr / 2 - disc, 0);
  const angle = Math.abs(s[0][1]) > 1e-12 ? Math.atan2(l1 - s[0][0], s[0][1]) : (s[0][0] >= s[1][1] ? 0 : Math.PI / 2);
  return { a: Math.sqrt(l1), b: Math.sqrt(l2), angle };
}

function arrow(ctx, x0, y0, dx, dy, color) {
  const n = Math.hypot(dx, dy);
  ctx.strokeStyle = color;
  ctx.fillStyle = color;
  ctx.lineWidth = 4;
  ctx.beginPath();
  ctx.moveTo(x0, y0);
  ctx.lineTo(x0 + dx, y0 + dy);
  ctx.stroke();
  if (n < 1) return;
  const ux = dx / n, uy = dy / n, head = Math.min(14, n * 0.5);
  ctx.beginPath();
  ctx.moveTo(x0 + dx, y0 + dy);
  ctx.lineTo(x0 + dx - head * ux - head * 0.5 * uy, y0 + dy - head * uy + head * 0.5 * ux);
  ctx.lineTo(x0 + dx - head * ux + head * 0.5 * uy, y0 + dy - head * uy - head * 0.5 * ux);
  ctx.fill();
}

// Side view (x right, z up) and top view (x right, y up: the robot's left) of F_ext (1 cm per N)
// and the stiffness ellipsoid, both centred on the TCP; `pxPerM` pixels per metre.
export function drawForceView(ctx, w, h, feed, pxPerM = 700) {
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#0d0f12";
  ctx.fillRect(0, 0, w, h);
  const views = [["side (x, z)", 0, 2], ["top (x, y)", 0, 1]];
  views.forEach(([label, i, j], v) => {
    const cx = (w / 4) * (2 * v + 1), cy = h / 2;
    ctx.strokeStyle = "#2c323b";
    ctx.lineWidth = 1;
    ctx.strokeRect((w / 2) * v + 4, 4, w / 2 - 8, h - 8);
    ctx.fillStyle = "#8b929c";
    ctx.font = "13px system-ui, sans-serif";
    ctx.fillText(label, (w / 2) * v + 10, 20);
    if (!feed) return;
    if (feed.ellipsoid) {
      const e = ellipseOf(feed.ellipsoid, i, j);
      ctx.strokeStyle = "#b07cff";
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.ellipse(cx, cy, Math.max(e.a * pxPerM, 1), Math.max(e.b * pxPerM, 1), -e.angle, 0, 2 * Math.PI);
      ctx.stroke();
    }
    const f = feed.force || [0, 0, 0];
    const color = GAUGE_COLORS[feed.gauge ? feed.gauge.state : "none"];
    arrow(ctx, cx, cy, f[i] * 0.01 * pxPerM, -f[j] * 0.01 * pxPerM, color);
    ctx.fillStyle = "#ffffff";
    ctx.beginPath();
    ctx.arc(cx, cy, 4, 0, 2 * Math.PI);
    ctx.fill();
  });
}

// The status lines ([text, style] pairs) from the top-left corner.
export function drawLines(ctx, x, y, lines, size) {
  ctx.font = `${size}px ui-monospace, monospace`;
  ctx.textBaseline = "top";
  lines.forEach(([text, style], k) => {
    ctx.fillStyle = STYLE_COLORS[style] || STYLE_COLORS[""];
    ctx.fillText(text, x, y + k * size * 1.3);
  });
}
