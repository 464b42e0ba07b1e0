// A unit's page: its latest calibration (or a chosen earlier one) and the history of its runs.
import { fmt, getJSON, h, health, verdictBadge, watchLine } from "/static/common.js";

const serial = decodeURIComponent(location.pathname.split("/").pop());
document.title = `linecal · ${serial}`;
const main = document.getElementById("main");
const AXES = ["x", "y", "z"];

const fileUrl = (row, name) =>
  `/files/${encodeURIComponent(row.unit_serial)}/${encodeURIComponent(row.run_id)}/${encodeURIComponent(name)}`;

function checksTable(title, checks) {
  if (!checks.length) return null;
  return h("div", {}, h("h4", {}, title), h("table", { "data-role": "checks" },
    h("tr", {}, ["check", "value", "low", "high", "unit", "result", "detail"].map((t) => h("th", {}, t))),
    checks.map((c) => h("tr", { "data-check": c.name },
      h("td", {}, c.name), h("td", { class: "num" }, fmt(c.value, 5)), h("td", { class: "num" }, fmt(c.low, 5)),
      h("td", { class: "num" }, fmt(c.high, 5)), h("td", {}, c.unit),
      h("td", { class: c.passed === true ? "pass" : (c.passed === false ? "fail" : "none") },
        c.passed === true ? "PASS" : (c.passed === false ? "FAIL" : "not done")),
      h("td", {}, c.detail)))));
}

function diag(values) {
  // a full model's 3x3 matrix shows its diagonal here; the cross-axis terms are in calibration.json
  return Array.isArray(values[0]) ? values.map((row, i) => row[i]) : values;
}

function sensorSection(name, cal) {
  if (cal.reason !== undefined) {
    return h("section", {}, h("h3", {}, `${name}: `, verdictBadge(cal.verdict)), h("p", { class: "error" }, cal.reason));
  }
  const q = cal.quality;
  const gain = diag(cal.gain);
  // the expanded uncertainty U = 2u (k = 2), as a calibration certificate states it
  const U = (u) => (u === null || u === undefined ? null : 2 * u);
  const gsd = diag(q.gain_std).map(U);
  const bsd = q.bias_std.map(U);
  const unit = cal.output_unit;
  const budget = (q.uncertainty_budget || []).map((t) => {
    const rel = Math.max(0, ...diag(t.gain).map((u, i) => (u === null || !gain[i] ? 0 : Math.abs(u / gain[i]))));
    return { name: t.name, rel, detail: t.detail };
  }).filter((t) => t.rel > 0).sort((a, b) => b.rel - a.rel);
  return h("section", { "data-sensor": name },
    h("h3", {}, `${name} (${cal.model} model) `, verdictBadge(cal.verdict)),
    h("table", {},
      // short headers, their units on a line of their own: the columns stay as narrow as their numbers
      h("tr", {}, ["axis", "gain K", "± U", "bias b", "± U", "bias B"].map((t) => h("th", {}, t))),
      h("tr", { class: "units", "data-role": "units" },
        ["", `${unit}/count`, `${unit}/count`, unit, unit, "counts"].map((t) => h("th", {}, t))),
      AXES.map((a, i) => h("tr", {}, h("td", {}, a), h("td", { class: "num" }, fmt(gain[i], 6)),
        h("td", { class: "num" }, fmt(gsd[i], 3)), h("td", { class: "num" }, fmt(cal.bias[i], 6)),
        h("td", { class: "num" }, fmt(bsd[i], 3)), h("td", { class: "num" }, fmt(cal.bias_raw[i], 6))))),
    budget.length ? h("p", { "data-role": "budget" }, "U = 2u (k = 2); u of the gains by source: ",
      budget.map((t) => `${t.name} ${fmt(t.rel, 2)}`).join(", ")) : null,
    h("p", {}, `residual rms ${fmt(q.rms)} ${q.residual_unit}, max ${fmt(q.max_abs_residual)} ${q.residual_unit}; `
      + `${q.n_samples} samples; solver ${q.solver_status} in ${q.iterations} iterations`),
    checksTable(`${name} checks`, cal.checks));
}

function verificationSection(v) {
  // the calibration written into the unit, read back at poses the fit did not use (its checks: verify_*)
  if (!v) return null;
  const how = v.output === "unit" ? `read from the unit after the write (${v.writer})`
    : "the new calibration applied on the line to raw counts (the product names no writer)";
  const pct = (x) => (x === null || x === undefined ? "–" : `${(x * 100).toFixed(3)} %`);
  return h("section", { "data-role": "verification" },
    h("h3", {}, "verification"),
    h("p", {}, how, v.reason ? `; ${v.reason}` : ""),
    v.poses.length ? h("table", {},
      h("tr", {}, ["pose (pan, roll, tilt)", "|a| error", "|m| error", "gravity error", "dip", "move (gimbal)",
        "move (gyro)"].map((t) => h("th", {}, t))),
      h("tr", { class: "units" }, ["deg", "", "", "deg", "deg", "deg", "deg"].map((t) => h("th", {}, t))),
      v.poses.map((p) => h("tr", { "data-pose": p.pose_deg.join(",") },
        h("td", { class: "num" }, p.pose_deg.map((a) => fmt(a, 4)).join(", ")),
        h("td", { class: "num" }, pct(p.accel_magnitude_error_rel)), h("td", { class: "num" }, pct(p.mag_magnitude_error_rel)),
        h("td", { class: "num" }, fmt(p.gravity_angle_deg, 3)), h("td", { class: "num" }, fmt(p.dip_deg, 4)),
        h("td", { class: "num" }, fmt(p.move_angle_deg, 4)), h("td", { class: "num" }, fmt(p.move_gyro_deg, 4)))))
      : null);
}

function render(data, index) {
  const entry = data.history[index];
  const rec = entry.record;
  const row = entry.row;
  const plots = entry.files.filter((f) => f.endsWith(".png"));
  const downloads = entry.files.filter((f) => f.endsWith(".json") || f.endsWith(".csv"));
  main.replaceChildren(...[
    h("h2", {}, `Unit ${serial} `, verdictBadge(rec.verdict)),
    entry.failed_checks.length ? h("p", { class: "error", "data-role": "failed" },
      `failed: ${entry.failed_checks.join(", ")}`) : null,
    h("p", {}, `${index === 0 ? "latest" : "earlier"} calibration: run ${rec.run_id} on ${rec.station} slot ${rec.slot}, `
      + `${rec.started_at} – ${rec.ended_at}; product ${rec.product_name || "none (UNRATED)"}; `
      + `routine ${rec.routine_name}; linecal ${rec.software_version}`),
    h("p", {}, "download: ", downloads.map((f) => [h("a", { href: `${fileUrl(row, f)}?download=1`, "data-file": f }, f), " "])),
    h("p", {}, "export for firmware: ", [["c-header", "C header"], ["json", "JSON"], ["csv", "CSV"]].map(([f, label]) =>
      [h("a", { href: `/export/${encodeURIComponent(row.unit_serial)}/${encodeURIComponent(row.run_id)}?format=${f}`,
        "data-export": f }, label), " "])),
    sensorSection("accel", rec.accel), sensorSection("mag", rec.mag), sensorSection("gyro", rec.gyro),
    verificationSection(rec.verification),
    checksTable("unit checks", rec.checks),
    h("h3", {}, "plots"),
    plots.length ? h("div", { class: "plots" }, plots.map((f) => h("img", { src: fileUrl(row, f), alt: `${f} of ${serial}`, "data-plot": f })))
      : h("p", {}, "no plots (yet): the results service draws them after filing the record"),
    h("h3", {}, `history (${data.history.length} calibration${data.history.length > 1 ? "s" : ""})`),
    h("table", { "data-role": "history" },
      h("tr", {}, ["ended", "run", "station", "verdict", ""].map((t) => h("th", {}, t))),
      data.history.map((e, i) => h("tr", {}, h("td", {}, e.row.ended_at), h("td", {}, e.row.run_id),
        h("td", {}, e.row.station), h("td", { class: e.row.verdict === "PASS" ? "pass" : "fail" }, e.row.verdict),
        h("td", {}, i === index ? "shown" : h("a", { href: `?run=${encodeURIComponent(e.row.run_id)}`,
          onclick: (ev) => { ev.preventDefault(); history.replaceState(null, "", `?run=${encodeURIComponent(e.row.run_id)}`); render(data, i); } }, "show"))))),
  ].filter((x) => x !== null));
}

// The plots are drawn after the record is filed: while the shown run has none, look again every 2 s.
let tries = 0;
function load() {
  getJSON(`/api/unit/${encodeURIComponent(serial)}`).then((data) => {
    const run = new URLSearchParams(location.search).get("run");
    const i = Math.max(0, data.history.findIndex((e) => e.row.run_id === run));
    render(data, i);
    if (!data.history[i].files.some((f) => f.endsWith(".png")) && ++tries < 60) setTimeout(load, 2000);
  }).catch((err) => main.replaceChildren(h("h2", {}, `Unit ${serial}`), h("p", { class: "error" }, err.message)));
}
load();
watchLine(health); // the header shows the services' health on every page
