// Manual control of one gimbal: live angles from the state stream, jog each axis, home. Idle gimbals only.
import { deg, h, health, may, postJSON, watchLine } from "/static/common.js";

const sid = decodeURIComponent(location.pathname.split("/").pop());
document.title = `linecal · ${sid} manual control`;
const main = document.getElementById("main");
const AXES = [["pan", "pan_deg"], ["roll", "roll_deg"], ["tilt", "tilt_deg"]];
const status = h("p", { class: "run", "data-role": "status" }, "waiting for the station's state…");
const reply = h("p", { class: "reply", "data-role": "reply" });
const fields = {};
const nows = {};
const targets = {};
const buttons = [];
let state = null;
let seeded = false;

async function send(payload) {
  try {
    const r = await postJSON(`/api/station/${encodeURIComponent(sid)}/command`, payload);
    reply.textContent = r.accepted ? `${payload.command} accepted` : `refused: ${r.reason}`;
    reply.className = r.accepted ? "reply" : "reply bad";
  } catch (err) {
    reply.textContent = err.message;
    reply.className = "reply bad";
  }
}

function jog() {
  const payload = { command: "jog" };
  for (const [, key] of AXES) payload[key] = Number(fields[key].value);
  return send(payload);
}

const axisBoxes = AXES.map(([name, key]) => {
  nows[key] = h("div", { class: "now", "data-axis": name }, "–");
  targets[key] = h("div", { class: "target" }, "");
  fields[key] = h("input", { type: "number", step: "any", value: "0", "aria-label": `${name} angle (deg)`,
    "data-field": name });
  fields[key].addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); jog(); } });
  const step = (d) => {
    const b = h("button", { type: "button", "data-jog": `${name}${d > 0 ? "+" : ""}${d}` }, `${d > 0 ? "+" : ""}${d}°`);
    b.addEventListener("click", () => {
      fields[key].value = String(Number(fields[key].value) + d);
      jog();
    });
    buttons.push(b);
    return b;
  };
  return h("div", { class: "axis" }, h("strong", {}, `${name} (deg)`), nows[key], targets[key],
    h("div", { class: "jog" }, step(-10), step(-1), step(1), step(10)),
    h("div", { class: "jog" }, fields[key]));
});
const go = h("button", { type: "button", class: "go", "data-role": "jog" }, "Move to these angles");
go.addEventListener("click", jog);
const home = h("button", { type: "button", "data-role": "home" }, "Home");
home.addEventListener("click", () => send({ command: "home" }));
buttons.push(go, home);

main.append(h("h2", {}, `${sid}: manual control`), status,
  h("div", { class: "angles" }, axisBoxes), h("div", { class: "buttons" }, go, home), reply,
  h("p", {}, h("a", { href: "/" }, "back to the line")));

watchLine((snap) => {
  health(snap);
  const st = snap.stations.find((s) => s.station === sid);
  state = st ? st.state : null;
  // no state yet (the station was idle before this console joined): it may be moved; it refuses if busy
  const idle = st && st.alive && !(state && state.run_id) && !["starting", "running"].includes(st.run_status);
  for (const b of buttons) b.disabled = !idle || !may(b.dataset.role === "home" ? "home" : "jog");
  if (!st) status.textContent = `station ${sid} is not on the bus`;
  else if (st.alive === false) status.textContent = `${sid} is GONE`;
  else if (!may("jog")) status.textContent = `${sid}: only an engineer may move a gimbal by hand`;
  else status.textContent = idle ? `${sid} is idle: it can be moved` : `${sid} is busy (${st.run_status}): wait or abort on the line page`;
  if (!state) return;
  for (const [, key] of AXES) {
    nows[key].textContent = deg(state.reported[key]);
    targets[key].textContent = `target ${deg(state.target[key])}${state.moving ? " (moving)" : ""}`;
    if (!seeded) fields[key].value = String(state.target[key]);
  }
  seeded = true;
});
