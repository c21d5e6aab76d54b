// The operator screen's drawing (python -m jaxforge.deploy hmi).  The layout (zones, coils, pyrometers, limits)
// comes from the server's line description file (/api/layout), never from this script; the state from
// server-sent events (/api/stream).  Lengths along the line are to scale; heights are not (a 0.13 m bar
// would be a line of one pixel).
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";
const W = 1240, X0 = 30, X1 = 1195;           // the line's drawing: entry at X0, shear at X1
const COIL_Y = 58, COIL_H = 44, BAR_Y = 72, BAR_H = 16;
const PYRO_Y = 108, POWER_Y = 178, POWER_H = 14, SCALE_Y = 262;
const FLAGS = ["used", "no bar", "invalid", "stuck", "outlier"];   // PyrometerFlags (jaxforge.estimate)
let layout = null, scale = 1;

function el(tag, attrs, parent, text) {
  const e = document.createElementNS(SVGNS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}
function xpx(m) { return X0 + m * scale; }
function fmt(x, digits) { return (x === null || x === undefined) ? "-" : Number(x).toFixed(digits); }
function byId(id) { return document.getElementById(id); }
// Every text from the PLC, the record or the line file goes into the page escaped: a user name in a refused
// login, a controller id or an event is data, never markup.
function esc(x) {
  return String(x === null || x === undefined ? "" : x).replace(/[&<>"']/g,
    c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"})[c]);
}

// Surface temperature colour: dark blue (ambient) - red (Curie point) - orange - yellow (the window) - white
// (the limit and above).  Stops in C; the window's and the limit's from the line file.
function colourStops() {
  const L = layout.limits;
  return [[layout.ambient_c, [30, 40, 120]], [400, [110, 40, 150]], [770, [200, 40, 40]],
          [L.required_c[0], [245, 130, 20]], [L.target_c, [250, 220, 40]], [L.max_temperature_c, [255, 255, 255]]];
}
function colour(t) {
  if (t === null || t === undefined) return "#3a424b";
  const s = colourStops();
  if (t <= s[0][0]) return `rgb(${s[0][1].join(",")})`;
  for (let i = 1; i < s.length; i++) {
    if (t <= s[i][0]) {
      const f = (t - s[i - 1][0]) / (s[i][0] - s[i - 1][0]);
      const c = s[i - 1][1].map((a, k) => Math.round(a + f * (s[i][1][k] - a)));
      return `rgb(${c.join(",")})`;
    }
  }
  return "rgb(255,255,255)";
}

function drawLine() {
  const svg = byId("line");
  svg.innerHTML = "";
  scale = (X1 - X0) / layout.line_length_m;
  el("rect", {x: 0, y: 0, width: W, height: 300, fill: "#1d232a"}, svg);
  // The rollers' axis, entry to shear.
  el("line", {x1: X0, y1: BAR_Y + BAR_H / 2, x2: X1, y2: BAR_Y + BAR_H / 2, stroke: "#3d4650", "stroke-width": 1},
     svg);
  const zones = el("g", {id: "zones-drawn"}, svg);
  layout.zones.forEach((z, i) => {
    const g = el("g", {class: "zone", "data-zone": i}, zones);
    const a = z.coils[0][0], b = z.coils[z.coils.length - 1][1];
    el("rect", {x: xpx(a) - 1, y: COIL_Y - 22, width: (b - a) * scale + 2, height: 16, rx: 3,
                fill: z.controlled ? "#1f4e79" : "#3a424b"}, g);
    el("text", {x: xpx((a + b) / 2), y: COIL_Y - 10, "text-anchor": "middle"}, g, z.name);
    for (const [s, e] of z.coils) {
      el("rect", {class: "coil", x: xpx(s), y: COIL_Y, width: Math.max(1, (e - s) * scale), height: COIL_H,
                  fill: "none", stroke: z.controlled ? "#64b5f6" : "#9e9e9e", "stroke-width": 1.5}, g);
    }
    // Applied power (filled) against the zone's maximum; the setpoint as a tick.
    el("rect", {x: xpx(a), y: POWER_Y, width: (b - a) * scale, height: POWER_H, fill: "#2c343d"}, g);
    el("rect", {class: "power", id: `power-${i}`, x: xpx(a), y: POWER_Y, width: 0, height: POWER_H,
                fill: z.controlled ? "#42a5f5" : "#9e9e9e"}, g);
    if (z.controlled) {
      el("line", {id: `setpoint-${i}`, x1: xpx(a), x2: xpx(a), y1: POWER_Y - 3, y2: POWER_Y + POWER_H + 3,
                  stroke: "#ffeb3b", "stroke-width": 2, visibility: "hidden"}, g);
    }
    el("text", {id: `power-text-${i}`, x: xpx((a + b) / 2), y: POWER_Y + POWER_H + 13, "text-anchor": "middle"},
       g, "-");
    if (z.controlled) {
      el("text", {id: `setpoint-text-${i}`, x: xpx((a + b) / 2), y: POWER_Y + POWER_H + 26,
                  "text-anchor": "middle", fill: "#ffeb3b"}, g, "");
    }
  });
  el("text", {x: X0 - 26, y: POWER_Y + 11}, svg, "MW");
  el("g", {id: "bars"}, svg);
  const pyros = el("g", {id: "pyrometers-drawn"}, svg);
  layout.pyrometers.forEach((p, j) => {
    const g = el("g", {class: "pyrometer"}, pyros);
    el("path", {id: `pyro-mark-${j}`, d: `M ${xpx(p)} ${PYRO_Y - 6} l -4 7 l 8 0 z`, fill: "#9e9e9e"}, g);
    el("text", {id: `pyro-text-${j}`, x: xpx(p) + 3, y: PYRO_Y + 4, transform: `rotate(90 ${xpx(p) + 3} ${PYRO_Y + 4})`,
                "font-size": 10}, g, "");
  });
  // The shear and a metre scale.
  el("line", {x1: X1, y1: COIL_Y - 26, x2: X1, y2: COIL_Y + COIL_H + 6, stroke: "#ff5252", "stroke-width": 2}, svg);
  el("text", {x: X1 + 3, y: COIL_Y - 12, fill: "#ff8a80"}, svg, "shear");
  const step = layout.line_length_m > 40 ? 10 : 5;
  for (let m = 0; m <= layout.line_length_m + 1e-9; m += step) {
    el("line", {x1: xpx(m), x2: xpx(m), y1: SCALE_Y - 4, y2: SCALE_Y + 2, stroke: "#8a949e"}, svg);
    el("text", {x: xpx(m), y: SCALE_Y + 14, "text-anchor": "middle"}, svg, `${m} m`);
  }
  el("line", {x1: X0, x2: X1, y1: SCALE_Y - 1, y2: SCALE_Y - 1, stroke: "#8a949e"}, svg);
  // Colour legend.
  const defs = el("defs", {}, svg), grad = el("linearGradient", {id: "tscale"}, defs);
  const s = colourStops(), lo = s[0][0], hi = s[s.length - 1][0];
  for (const [t, c] of s) el("stop", {offset: `${100 * (t - lo) / (hi - lo)}%`, "stop-color": `rgb(${c.join(",")})`},
                              grad);
  el("rect", {x: 920, y: 6, width: 200, height: 10, fill: "url(#tscale)"}, svg);
  el("text", {x: 912, y: 15, "text-anchor": "end"}, svg, `surface ${lo} C`);
  el("text", {x: 1126, y: 15}, svg, `${hi} C`);
  byId("line-name").textContent = layout.summary;
  byId("title").textContent = `induction heater: ${layout.name}`;
}

function drawBar(v) {
  const g = byId("bars");
  g.innerHTML = "";
  if (v.TailPosition === undefined || v.TailPosition === null) return;
  const L = layout.line_length_m, tail = v.TailPosition, head = tail + layout.bar_length_m;
  const a = Math.max(0, tail), b = Math.min(L, head);
  if (b <= a) return;
  const box = {y: BAR_Y, height: BAR_H};
  const seg = v.SegmentTemperature, on = v.SegmentOnLine;
  if (seg && seg.length) {  // the twin's own segments (serve-twin --soft-sensor)
    const dx = layout.bar_length_m / seg.length;
    seg.forEach((t, k) => {
      const s = tail + k * dx, e = s + dx;
      if ((on && !on[k]) || e <= 0 || s >= L) return;
      const r = el("rect", {class: "segment", x: xpx(Math.max(0, s)), width: Math.max(1, (Math.min(L, e) -
                  Math.max(0, s)) * scale), ...box, fill: colour(t)}, g);
      el("title", {}, r, `segment ${k + 1}: ${fmt(t, 0)} C`);
    });
  } else {  // the pyrometers under the bar: each colours its part of the bar (halfway to its neighbours)
    el("rect", {class: "segment", x: xpx(a), width: (b - a) * scale, ...box, fill: colour(null)}, g);
    const P = layout.pyrometers, T = v.PyrometerTemperature || [], present = v.PyrometerBarPresent || [];
    P.forEach((p, j) => {
      if (!present[j] || T[j] === null || T[j] === undefined) return;
      const lo = Math.max(a, j > 0 ? (P[j - 1] + p) / 2 : p - 0.5), hi = Math.min(b, j + 1 < P.length ?
                   (p + P[j + 1]) / 2 : L);
      if (hi <= lo) return;
      const r = el("rect", {class: "segment", x: xpx(lo), width: Math.max(1, (hi - lo) * scale), ...box,
                            fill: colour(T[j])}, g);
      el("title", {}, r, `pyrometer ${j + 1}: ${fmt(T[j], 0)} C`);
    });
  }
  el("rect", {x: xpx(a), y: BAR_Y, width: (b - a) * scale, height: BAR_H, fill: "none", stroke: "#e0e0e0",
              "stroke-width": 1}, g);
}

function drawZonesAndPyrometers(v, charge) {
  const rows = ["<tr><th>zone</th><th>applied</th><th>setpoint</th><th>max</th><th>recipe</th></tr>"];
  layout.zones.forEach((z, i) => {
    const p = v.ZonePower ? v.ZonePower[i] : null, sp = z.setpoint ? v[z.setpoint] : null;
    const bar = byId(`power-${i}`), a = z.coils[0][0], b = z.coils[z.coils.length - 1][1];
    bar.setAttribute("width", p === null ? 0 : Math.max(0, Math.min(1, p / z.max_power_w)) * (b - a) * scale);
    byId(`power-text-${i}`).textContent = `${fmt(p === null ? null : p / 1e6, 2)} / ${fmt(z.max_power_w / 1e6, 1)}`;
    if (z.controlled) {
      const t = byId(`setpoint-${i}`);
      if (sp !== null && sp !== undefined) {
        const x = xpx(a) + Math.max(0, Math.min(1, sp / z.max_power_w)) * (b - a) * scale;
        t.setAttribute("x1", x); t.setAttribute("x2", x); t.setAttribute("visibility", "visible");
        byId(`setpoint-text-${i}`).textContent = `set ${fmt(sp / 1e6, 3)}`;
      } else {
        t.setAttribute("visibility", "hidden");
      }
    }
    rows.push(`<tr class="zone-row"><td>${esc(z.name)}${z.controlled ? " *" : ""}</td><td>${fmt(p === null ? null :
              p / 1e6, 3)}</td><td>${z.controlled ? fmt(sp === undefined ? null : sp / 1e6, 3) : "fixed"}</td>` +
              `<td>${fmt(z.max_power_w / 1e6, 2)}</td><td>${fmt(z.recipe_w / 1e6, 2)}</td></tr>`);
  });
  byId("zones").innerHTML = rows.join("") + `<tr><td colspan="5" class="muted">* controlled; ` +
    `${esc(charge.who)}: ${esc(charge.detail)}</td></tr>`;
  const T = v.PyrometerTemperature || [], present = v.PyrometerBarPresent || [], flags = v.PyrometerFlags || [];
  const cells = [];
  layout.pyrometers.forEach((p, j) => {
    const t = T[j], on = present[j], f = flags[j];
    const mark = byId(`pyro-mark-${j}`);
    if (mark) mark.setAttribute("fill", on ? colour(t) : "#5a636d");
    const text = byId(`pyro-text-${j}`);
    if (text) text.textContent = on ? fmt(t, 0) : "";
    const flag = f !== undefined && f > 1 ? ` <span class="alarm">${FLAGS[f] || f}</span>` : "";
    cells.push(`<div class="pyro-cell" title="${fmt(p, 2)} m, ${esc(layout.zones[layout.pyrometer_zone[j]].name)}">` +
               `#${j + 1} <b style="color:${on ? colour(t) : "#8a949e"}">${on ? fmt(t, 0) : "no bar"}</b>${flag}</div>`);
  });
  byId("pyrometers").innerHTML = cells.join("");
}

function drawPieces(s) {
  const svg = byId("pieces"), L = layout.limits;
  svg.innerHTML = "";
  let bars = [];
  if (s.record && s.record.pieces && s.record.pieces.length) {
    bars = s.record.pieces;
  } else if (s.plc.values.PieceExitTemperature) {  // the PLC's last finished bar, in cutting order (head first)
    const t = s.plc.values.PieceExitTemperature.slice().reverse();
    if (t.some(x => x !== null)) bars = [{bar: (s.plc.values.BarNumber || 1) - 1, exit_c: t}];
  }
  const all = bars.flatMap(b => b.exit_c).filter(x => x !== null);
  const lo = Math.min(L.required_c[0] - 30, ...all), hi = Math.max(L.max_temperature_c + 10, ...all);
  const top = 14, bottom = 196, left = 60, right = W - 10;
  const y = t => bottom - (t - lo) / (hi - lo) * (bottom - top);
  el("rect", {x: left, y: y(L.required_c[1]), width: right - left, height: y(L.required_c[0]) - y(L.required_c[1]),
              fill: "#3b3a20"}, svg);
  el("rect", {x: left, y: y(L.desired_c[1]), width: right - left, height: y(L.desired_c[0]) - y(L.desired_c[1]),
              fill: "#1f4d2a"}, svg);
  el("line", {x1: left, x2: right, y1: y(L.target_c), y2: y(L.target_c), stroke: "#81c784", "stroke-dasharray": "4 3"},
     svg);
  el("line", {x1: left, x2: right, y1: y(L.max_temperature_c), y2: y(L.max_temperature_c), stroke: "#ff5252"}, svg);
  for (const [t, name] of [[L.required_c[0], "required"], [L.desired_c[0], "desired"], [L.desired_c[1], ""],
                           [L.required_c[1], ""], [L.max_temperature_c, "limit"]]) {
    el("text", {x: left - 4, y: y(t) + 4, "text-anchor": "end"}, svg, `${t}`);
    if (name) el("text", {x: right - 4, y: y(t) - 3, "text-anchor": "end", fill: "#9fb3c8"}, svg, name);
  }
  const n = bars.reduce((k, b) => k + b.exit_c.length, 0) + Math.max(0, bars.length - 1) * 3;
  const dx = n ? (right - left - 20) / n : 1;
  let k = 0;
  const summary = [];
  for (const b of bars) {
    const x0 = left + 10 + k * dx;
    let desired = 0, required = 0, count = 0;
    b.exit_c.forEach((t, i) => {
      if (t === null) return;
      count++;
      const inD = t >= L.desired_c[0] && t <= L.desired_c[1], inR = t >= L.required_c[0] && t <= L.required_c[1];
      desired += inD; required += inR;
      const c = el("circle", {class: "piece", cx: left + 10 + (k + i) * dx, cy: y(t), r: 3,
                              fill: inD ? "#66bb6a" : inR ? "#ffb74d" : "#ff5252"}, svg);
      el("title", {}, c, `bar ${b.bar} piece ${i + 1}: ${fmt(t, 1)} C`);
    });
    el("text", {x: (x0 + left + 10 + (k + b.exit_c.length) * dx) / 2, y: bottom + 16, "text-anchor": "middle"}, svg,
       `bar ${b.bar}`);
    summary.push(`bar ${b.bar}: ${count} pieces, ${desired} in the desired window [${L.desired_c.join(", ")}] C, ` +
                 `${required} in the required [${L.required_c.join(", ")}] C`);
    k += b.exit_c.length + 3;
  }
  if (!bars.length) el("text", {x: W / 2, y: 110, "text-anchor": "middle"}, svg, "no finished bar yet");
  byId("pieces-summary").textContent = summary.join("; ");
}

function badge(id, text, kind) {
  const e = byId(id);
  e.textContent = text;
  e.className = `badge ${kind}`;
}

function update(s) {
  const plc = s.plc, v = plc.values || {};
  const up = plc.state === "connected";
  badge("plc-state", up ? (plc.stale ? "connected, no new cycle" : "connected") : plc.state,
        up ? (plc.stale ? "warn" : "ok") : "bad");
  byId("disconnected").style.display = up ? "none" : "block";
  byId("disconnected").textContent = up ? "" : `PLC ${plc.state}: ${plc.error || ""} (retrying)`;
  const rec = s.record;
  if (!rec) badge("record-state", "none", "off");
  else if (rec.state === "ok") badge("record-state", `${rec.counts.cycles} cycles`, "ok");
  else badge("record-state", rec.state === "absent" ? "not yet made" : "error", rec.state === "absent" ? "warn" : "bad");
  byId("cycle").textContent = up ? v.Cycle : "-";
  byId("sim-time").textContent = up ? `${fmt(v.SimTime, 0)} s` : "-";
  byId("bar-number").textContent = up ? v.BarNumber : "-";
  byId("bar-time").textContent = up ? `${fmt(v.BarTime, 0)} s` : "-";
  byId("mode").textContent = up ? v.Mode + (v.Mode === "warm hold" ? ` (${fmt(v.HoldTime, 0)} s)` : "") : "-";
  const charge = s.in_charge;
  byId("charge").textContent = charge.who;
  byId("charge").style.color = {"DRL_n": "#81c784", "DRL_wh": "#4fc3f7", "MPC": "#ce93d8", "shadow": "#b0bec5",
                                "recipe fallback": "#ffb74d", "unknown": "#ff8a80"}[charge.who] || "#e6e6e6";
  byId("charge-detail").textContent = `in charge: ${charge.detail}`;
  drawBar(up ? v : {});
  drawZonesAndPyrometers(up ? v : {}, charge);
  drawPieces(s);
  const alarms = s.alarms.map(a => `<li class="alarm">${esc(a.text)}</li>`);
  if (s.alarm_text) alarms.push(`<li class="alarm">PLC: ${esc(s.alarm_text)}</li>`);
  else if (s.active_alarms.length) alarms.push(`<li class="alarm">PLC: ${esc(s.active_alarms.join(", "))}</li>`);
  if (s.drift_text) alarms.push(`<li>controller: ${esc(s.drift_text)}</li>`);
  byId("alarms").innerHTML = alarms.length ? alarms.join("") : `<li class="muted">none</li>`;
  if (rec && rec.state === "ok") {
    const iv = rec.interventions;
    byId("interventions").className = "kv";
    byId("interventions").innerHTML = `last ${iv.window} cycles: shield in <b>${iv.shield_cycles}</b> ` +
      `(${iv.shield_zone_cycles} zone-cycles), safety filter in <b>${iv.filter_cycles}</b>` +
      (iv.recent.length ? "<br>" + iv.recent.map(r => `cycle ${esc(r.cycle)}: ${r.kind}, ${r.zones} zone(s)`).join("; ")
       : "");
    byId("events").innerHTML = rec.events.length ? rec.events.map(e =>
      `<li>${e.wall_time ? new Date(e.wall_time * 1000).toLocaleTimeString() : ""} cycle ${esc(e.cycle)}: ` +
      `${esc(e.event)}</li>`).join("") : `<li class="muted">none</li>`;
  }
}

function connect() {
  const source = new EventSource("/api/stream");
  source.onopen = () => badge("hmi-state", "live", "ok");
  source.onmessage = e => update(JSON.parse(e.data));
  source.onerror = () => {  // the HMI server itself: EventSource retries on its own
    badge("hmi-state", "disconnected", "bad");
    byId("disconnected").style.display = "block";
    byId("disconnected").textContent = "screen disconnected from the HMI server (retrying)";
  };
}

async function init() {
  for (;;) {
    try {
      layout = await (await fetch("/api/layout")).json();
      break;
    } catch (err) {
      badge("hmi-state", "disconnected", "bad");
      await new Promise(r => setTimeout(r, 1000));
    }
  }
  drawLine();
  connect();
}

init();
