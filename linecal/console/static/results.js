// Results: search the index by serial, line, station, dates and verdict; yield per station and day; CSV export.
import { getJSON, h, health, watchLine } from "/static/common.js";

document.querySelector('[data-nav="results"]').setAttribute("aria-current", "page");
const main = document.getElementById("main");
const params = new URLSearchParams(location.search);
const field = (name, label, type = "text") => {
  const input = h("input", { type, name, value: params.get(name) || "", "data-filter": name });
  return [input, h("label", {}, label, input)];
};
const [serial, serialL] = field("serial", "serial contains");
const [line, lineL] = field("line", "line");
const [station, stationL] = field("station", "station");
const [from, fromL] = field("from", "from (date)", "date");
const [to, toL] = field("to", "to (date)", "date");
const verdict = h("select", { name: "verdict", "data-filter": "verdict" },
  ["", "PASS", "FAIL", "ERROR", "UNRATED"].map((v) => h("option", { value: v, selected: params.get("verdict") === v }, v || "any")));
const csv = h("a", { "data-role": "csv", download: "linecal-results.csv" }, "Export CSV");
const out = h("div", { "data-role": "results" });
const form = h("form", { class: "filters", onsubmit: (e) => { e.preventDefault(); search(); } },
  serialL, lineL, stationL, fromL, toL, h("label", {}, "verdict", verdict), h("button", { type: "submit", class: "go" }, "Search"), csv);
main.append(h("h2", {}, "Results"), form, out);

function query() {
  const q = new URLSearchParams();
  for (const el of [serial, line, station, from, to, verdict]) if (el.value) q.set(el.name, el.value.trim());
  return q.toString();
}

function yieldTable(title, groups) {
  return h("table", { "data-role": `yield-${title}` },
    h("tr", {}, h("th", {}, title), h("th", {}, "PASS"), h("th", {}, "calibrations"), h("th", {}, "yield")),
    groups.map((g) => h("tr", {}, h("td", {}, g.key), h("td", { class: "num" }, g.passed), h("td", { class: "num" }, g.total),
      h("td", { class: "num" }, `${(100 * g.yield).toFixed(1)} %`))));
}

async function search() {
  const q = query();
  history.replaceState(null, "", q ? `?${q}` : location.pathname);
  csv.href = `/api/results.csv${q ? `?${q}` : ""}`;
  try {
    const data = await getJSON(`/api/results${q ? `?${q}` : ""}`);
    out.replaceChildren(
      h("p", {}, `${data.rows.length} calibration(s)`),
      h("div", { class: "filters" }, yieldTable("station", data.yield.station), yieldTable("day", data.yield.day)),
      h("table", { "data-role": "rows" },
        h("tr", {}, ["serial", "verdict", "line", "station", "ended", "run"].map((t) => h("th", {}, t))),
        data.rows.map((r) => h("tr", { "data-serial": r.unit_serial },
          h("td", {}, h("a", { href: `/unit/${encodeURIComponent(r.unit_serial)}?run=${encodeURIComponent(r.run_id)}` }, r.unit_serial)),
          h("td", { class: r.verdict === "PASS" ? "pass" : "fail" }, r.verdict), h("td", {}, r.line), h("td", {}, r.station),
          h("td", {}, r.ended_at), h("td", {}, r.run_id)))));
  } catch (err) {
    out.replaceChildren(h("p", { class: "error", "data-role": "error" }, err.message));
  }
}
search();
watchLine(health); // the header shows the services' health on every page
