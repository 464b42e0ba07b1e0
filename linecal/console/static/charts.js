// Control charts: per station, each rig check run by run with its centre line and 3-sigma limits from the
// station's own baseline, the Western Electric rules that fired, and the yield by hour (line and stations).
// Drawn as inline SVG from /api/control; nothing but the console's own scripts and styles.
import { fmt, getJSON, h, health, watchLine } from "/static/common.js";

document.querySelector('[data-nav="charts"]').setAttribute("aria-current", "page");
const main = document.getElementById("main");
const only = new URLSearchParams(location.search).get("station") || "";
if (only) document.title = `linecal · ${only} control charts`;
const NS = "http://www.w3.org/2000/svg";

// An SVG element: attributes as given (presentation only: the page's policy allows no inline styles).
function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== null && v !== undefined) el.setAttribute(k, String(v));
  for (const c of children.flat()) if (c !== null && c !== undefined) el.append(c instanceof Node ? c : String(c));
  return el;
}

const W = 600;
const H = 210;
const PAD = { left: 64, right: 78, top: 14, bottom: 28 };

// Sigma lines drawn: the control limits (3), the rules' zones (1, 2) and the centre line (0).
const LINES = [[3, "limit", "UCL"], [2, "zone", "+2σ"], [1, "zone", "+1σ"], [0, "centre", "CL"],
  [-1, "zone", "-1σ"], [-2, "zone", "-2σ"], [-3, "limit", "LCL"]];

function controlChart(chart, rules) {
  const pts = chart.points;
  const limits = chart.sigma !== null;
  const values = pts.map((p) => p.value);
  const levels = limits ? LINES.map(([k]) => chart.centre + k * chart.sigma) : [];
  let lo = Math.min(...values, ...levels);
  let hi = Math.max(...values, ...levels);
  const margin = (hi - lo) * 0.06 || Math.abs(hi) * 0.01 || 1e-6;
  lo -= margin;
  hi += margin;
  const span = W - PAD.left - PAD.right;
  const x = (i) => PAD.left + (pts.length === 1 ? span / 2 : (i * span) / (pts.length - 1));
  const y = (v) => PAD.top + ((hi - v) / (hi - lo)) * (H - PAD.top - PAD.bottom);
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "data-chart": chart.check,
    "aria-label": `${chart.label}, ${chart.unit}` });
  const base = pts.filter((p) => p.baseline).length;
  if (base > 0) {
    const end = base < pts.length ? (x(base - 1) + x(base)) / 2 : x(base - 1);
    svg.append(s("rect", { class: "baseline-zone", x: PAD.left, y: PAD.top, width: Math.max(end - PAD.left, 2),
      height: H - PAD.top - PAD.bottom }));
    svg.append(s("text", { class: "axis", x: PAD.left + 4, y: PAD.top + 11 }, "baseline"));
  }
  if (limits) {
    for (const [k, cls, name] of LINES) {
      const v = chart.centre + k * chart.sigma;
      svg.append(s("line", { class: cls, x1: PAD.left, x2: W - PAD.right, y1: y(v), y2: y(v), "data-line": name }));
      if (cls !== "zone") svg.append(s("text", { class: "axis", x: W - PAD.right + 4, y: y(v) + 4 }, `${name} ${fmt(v, 3)}`));
    }
  }
  svg.append(s("polyline", { class: "series", points: pts.map((p, i) => `${x(i)},${y(p.value)}`).join(" ") }));
  pts.forEach((p, i) => {
    const fired = p.rules.map((r) => `rule ${r}: ${rules[r]}`).join("; ");
    const cls = `point${p.baseline ? " base" : ""}${p.rules.length ? " signal" : ""}`;
    svg.append(s("circle", { class: cls, cx: x(i), cy: y(p.value), r: p.rules.length ? 5 : 3.5,
      "data-run-id": p.run_id, "data-rules": p.rules.join(" ") },
    s("title", {}, `run ${p.run + 1} (${p.run_id}), ended ${p.ended_at}: ${fmt(p.value, 4)} ${chart.unit}, mean of `
      + `${p.units} unit(s), ${p.passed} PASS${p.baseline ? "; baseline" : ""}${fired ? `; ${fired}` : ""}`)));
    if (p.rules.length) svg.append(s("text", { class: "rule-mark", x: x(i), y: y(p.value) - 8 }, p.rules.join(",")));
  });
  svg.append(s("text", { class: "axis", x: PAD.left - 4, y: y(hi - margin) + 4, "text-anchor": "end" }, fmt(hi - margin, 3)));
  svg.append(s("text", { class: "axis", x: PAD.left - 4, y: y(lo + margin) + 4, "text-anchor": "end" }, fmt(lo + margin, 3)));
  svg.append(s("text", { class: "axis", x: PAD.left, y: H - 8 }, `run ${pts[0].run + 1}`));
  svg.append(s("text", { class: "axis", x: W - PAD.right, y: H - 8, "text-anchor": "end" }, `run ${pts[pts.length - 1].run + 1}`));
  const head = limits
    ? `CL ${fmt(chart.centre, 4)}, sigma ${fmt(chart.sigma, 3)} ${chart.unit} (baseline's average moving range / 1.128)`
    : chart.note;
  return h("figure", { class: "control-chart", "data-check": chart.check },
    h("figcaption", {}, h("strong", {}, chart.label), ` (${chart.unit}) · ${head}`),
    svg,
    chart.signals.length ? h("ul", { class: "signals", "data-role": "signals" }, latestSignals(chart.signals)) : null);
}

// The latest runs a rule fired at (at most 3), each with the rules that did.
function latestSignals(signals) {
  const runs = [];
  for (const g of signals) {
    const last = runs[runs.length - 1];
    if (last && last.run === g.run) last.fired.push(g);
    else runs.push({ run: g.run, run_id: g.run_id, fired: [g] });
  }
  const judged = new Set(signals.map((g) => g.run)).size;
  return [
    ...runs.slice(-3).reverse().map((r) => h("li", { "data-run-id": r.run_id, "data-rules": r.fired.map((g) => g.rule).join(" ") },
      `run ${r.run + 1} (${r.run_id}): ${r.fired.map((g) => `rule ${g.rule} (${g.name}, ${g.side})`).join("; ")}`)),
    runs.length > 3 ? h("li", { class: "more" }, `rules fired at ${judged} runs in all`) : null,
  ];
}

function yieldBars(title, hours, role) {
  const bw = (W - PAD.left - PAD.right) / hours.length;
  const top = 16;
  const bottom = 104;
  const svg = s("svg", { viewBox: `0 0 ${W} 130`, class: "chart yield", role: "img", "aria-label": title,
    "data-role": role });
  svg.append(s("line", { class: "zone", x1: PAD.left, x2: W - PAD.right, y1: top, y2: top }));
  svg.append(s("text", { class: "axis", x: PAD.left - 4, y: top + 4, "text-anchor": "end" }, "100 %"));
  svg.append(s("text", { class: "axis", x: PAD.left - 4, y: bottom + 4, "text-anchor": "end" }, "0 %"));
  hours.forEach((hr, i) => {
    const x0 = PAD.left + i * bw;
    if (hr.total) {
      const yTop = bottom - hr.yield * (bottom - top);
      svg.append(s("rect", { class: `yield-bar${hr.yield < 1 ? " low" : ""}`, x: x0 + 1, y: yTop,
        width: Math.max(bw - 2, 1), height: Math.max(bottom - yTop, 1), "data-hour": hr.hour, "data-passed": hr.passed,
        "data-total": hr.total }, s("title", {}, `${hr.hour}: ${hr.passed} of ${hr.total} PASS`)));
      svg.append(s("text", { class: "axis", x: x0 + bw / 2, y: yTop - 3, "text-anchor": "middle" }, hr.total));
    }
    if (i % 3 === 0 || i === hours.length - 1) {
      svg.append(s("text", { class: "axis", x: x0 + bw / 2, y: bottom + 16, "text-anchor": "middle" }, hr.hour.slice(11, 13)));
    }
  });
  svg.append(s("text", { class: "axis", x: W - PAD.right + 4, y: bottom + 16 }, "hour (UTC)"));
  return h("figure", { class: "control-chart" }, h("figcaption", {}, h("strong", {}, title),
    " · PASS over calibrations per hour; the number over a bar: calibrations"), svg);
}

// A station: its flags, its yield by hour and, on its own page, its charts (the overview links to them).
function stationSection(st, data) {
  const hours = data.yield_by_hour.station[st.station];
  const href = `/charts?station=${encodeURIComponent(st.station)}`;
  return h("section", { class: "station-charts", "data-station": st.station },
    h("h3", {}, h("a", { href }, st.station), ` · ${st.runs} run(s) on file`,
      st.charts ? null : h("span", { class: "run" }, " · ", h("a", { href, "data-role": "charts" }, "its control charts"))),
    st.flags.length ? h("div", { class: "control-flag", "data-role": "control" },
      st.flags.map((f) => h("div", { class: "flag", "data-check": f.check, "data-rule": f.rule }, f.text))) : null,
    h("div", { class: "chart-grid" }, hours ? yieldBars(`${st.station}: yield by hour`, hours, "yield-station") : null,
      (st.charts || []).map((c) => controlChart(c, data.rules))));
}

async function show() {
  const out = h("div", { "data-role": "charts" });
  main.replaceChildren(h("h2", {}, only ? `Control charts: ${only}` : "Control charts"), out);
  try {
    const data = await getJSON(`/api/control${only ? `?station=${encodeURIComponent(only)}` : ""}`);
    out.replaceChildren(
      h("p", { class: "run" }, `Each point is one run: the mean of its units' value of the check. The centre line and the `
        + `3-sigma limits come from the station's first ${data.baseline_runs} runs (grey, not judged; sigma from their `
        + `average moving range / ${data.d2}); every later run is judged by the Western Electric rules: `
        + `${Object.entries(data.rules).map(([k, v]) => `${k}: ${v}`).join("; ")}.`),
      only ? h("p", {}, h("a", { href: "/charts" }, "all stations"))
        : h("div", { class: "chart-grid" }, yieldBars("Line: yield by hour", data.yield_by_hour.line, "yield-line")),
      ...(data.stations.length ? data.stations.map((st) => stationSection(st, data))
        : [h("p", {}, only ? `No run of ${only} is on file.` : "No run is on file yet.")]));
  } catch (err) {
    out.replaceChildren(h("p", { class: "error", "data-role": "error" }, err.message));
  }
}
show();
watchLine(health); // the header shows the services' health on every page
