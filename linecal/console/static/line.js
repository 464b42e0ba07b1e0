// The line page: one card per station, live from the server's event stream; a batch form on each card; a
// station a Western Electric rule flags on its control charts says so on its card.
import { deg, getJSON, h, health, may, postJSON, verdictBadge, watchLine } from "/static/common.js";

const main = document.getElementById("main");
const grid = h("div", { class: "cards", id: "cards" });
const empty = h("p", { hidden: true });
main.append(empty, grid);
document.querySelector('[data-nav="line"]').setAttribute("aria-current", "page");
const cards = new Map(); // station -> {root, parts, form}
const control = new Map(); // station -> its flags from /api/control/flags ({runs, flags})
const filed = new Map(); // station -> the run last seen filed: a newly filed run asks for the flags again

// Pause in typing (ms) after which the batch form's fields are checked.
const VALIDATE_DEBOUNCE_MS = 250;

const busy = (st) => ["starting", "running"].includes(st.run_status) || (st.state && st.state.run_id);

function makeCard(sid) {
  const parts = {
    alive: h("span", { class: "alive", "data-role": "alive" }),
    degraded: h("div", { class: "degraded", hidden: true, "data-role": "degraded" }),
    control: h("div", { class: "control-flag", hidden: true, "data-role": "control" }),
    run: h("div", { class: "run", "data-role": "run" }),
    bar: h("div", { class: "bar" }),
    pose: h("div", { class: "run", "data-role": "pose" }),
    slots: h("div", { class: "slots", "data-role": "slots" }),
    units: h("div", { class: "run", "data-role": "units", hidden: true }),
    reply: h("span", { class: "reply", "data-role": "reply" }),
  };
  const form = makeBatchForm(sid, parts);
  const root = h("section", { class: "card", "data-station": sid },
    h("h2", {}, sid, parts.alive),
    parts.degraded, parts.control, parts.run, h("div", { class: "progress" }, parts.bar), parts.pose, parts.slots, parts.units,
    form.el,
    h("div", { class: "buttons" }, form.start, form.abort,
      h("a", { href: `/station/${encodeURIComponent(sid)}`, "data-role": "manual" }, "manual control"),
      parts.reply));
  return { root, parts, form };
}

// One input per slot; Enter (a barcode scanner's last key) validates and moves to the next slot, then Start.
function makeBatchForm(sid, parts) {
  const el = h("form", { class: "batch", "data-role": "batch", onsubmit: (e) => e.preventDefault() },
    h("div", { class: "run" }, "Next batch: scan each unit into its slot (empty: no unit)"));
  const start = h("button", { type: "button", class: "go", "data-role": "start", disabled: true }, "Start");
  const abort = h("button", { type: "button", class: "stop", "data-role": "abort", disabled: true }, "Abort");
  const form = { el, start, abort, inputs: [], msgs: [], valid: false, station: null };

  // bumped by every check and every edit: an answer counts only if the fields are still the ones it checked
  let asked = 0;
  let timer = null;
  form.validate = async () => {
    clearTimeout(timer);
    const serials = form.inputs.map((i) => i.value.trim());
    const mine = ++asked;
    let res;
    try {
      res = await postJSON("/api/validate", { serials });
      if (mine !== asked) return false; // a newer check is under way and will answer
    } catch (err) {
      parts.reply.textContent = err.message;
      parts.reply.className = "reply bad";
      return false;
    }
    res.slots.forEach((s, i) => {
      const input = form.inputs[i];
      const msg = form.msgs[i];
      input.classList.toggle("bad", !s.ok);
      input.classList.toggle("retest", s.ok && s.retest);
      input.setAttribute("aria-invalid", s.ok ? "false" : "true");
      msg.textContent = !s.ok ? s.error : (s.retest ? `retest: ${s.serial} already has a PASS on file` : "");
      msg.className = !s.ok ? "msg bad" : (s.retest ? "msg warn" : "msg");
    });
    form.valid = res.ok;
    form.refresh();
    return res.ok;
  };
  form.refresh = () => {
    const st = form.station;
    start.disabled = !may("start") || !form.valid || !st || !st.alive || busy(st);
    abort.disabled = !may("abort") || !st || !st.alive || !busy(st);
  };
  form.setSlots = (n) => {
    while (form.inputs.length < n) {
      const i = form.inputs.length;
      const input = h("input", { type: "text", autocomplete: "off", spellcheck: "false", "data-slot": i,
        "aria-label": `${sid} slot ${i} serial`, placeholder: "scan serial" });
      input.addEventListener("keydown", (e) => {
        if (e.key !== "Enter") return;
        e.preventDefault();
        // focus moves at once: a scanner types the next code straight after its Enter; after the last
        // slot, Start takes the focus once the batch is valid (another Enter starts it)
        const next = form.inputs[i + 1];
        if (next) next.focus();
        form.validate().then((ok) => { if (!next && ok && !start.disabled) start.focus(); });
      });
      // checked as typed, once typing pauses; until then Start waits for the check of the current fields
      input.addEventListener("input", () => {
        asked += 1;
        form.valid = false;
        form.refresh();
        clearTimeout(timer);
        timer = setTimeout(form.validate, VALIDATE_DEBOUNCE_MS);
      });
      const msg = h("div", { class: "msg", "data-role": "slot-msg", "data-slot": i });
      form.inputs.push(input);
      form.msgs.push(msg);
      el.append(h("label", {}, `slot ${i}`, input), msg);
    }
  };
  start.addEventListener("click", async () => {
    if (!(await form.validate())) return;
    const serials = Object.fromEntries(form.inputs.map((inp, i) => [String(i), inp.value.trim()]));
    start.disabled = true;
    try {
      const reply = await postJSON(`/api/station/${encodeURIComponent(sid)}/command`, { command: "start", serials });
      parts.reply.textContent = reply.accepted ? "started" : `refused: ${reply.reason}`;
      parts.reply.className = reply.accepted ? "reply" : "reply bad";
      if (reply.accepted) {
        form.inputs.forEach((inp, i) => { inp.value = ""; form.msgs[i].textContent = ""; });
        form.valid = false;
      }
    } catch (err) {
      parts.reply.textContent = err.message;
      parts.reply.className = "reply bad";
    }
    form.refresh();
  });
  abort.addEventListener("click", async () => {
    try {
      const reply = await postJSON(`/api/station/${encodeURIComponent(sid)}/command`,
        { command: "abort", reason: "operator" });
      parts.reply.textContent = reply.accepted ? "abort sent" : `refused: ${reply.reason}`;
      parts.reply.className = reply.accepted ? "reply" : "reply bad";
    } catch (err) {
      parts.reply.textContent = err.message;
      parts.reply.className = "reply bad";
    }
  });
  return form;
}

// The card's flag: each chart a rule flags, naming the rule; data-control-runs says how many of the station's
// runs on file the flags were judged on.
function showControl(card, sid) {
  const got = control.get(sid) || { runs: 0, flags: [] };
  card.root.dataset.controlRuns = String(got.runs);
  card.parts.control.hidden = got.flags.length === 0;
  card.parts.control.replaceChildren(...(got.flags.length ? [
    h("div", {}, "CONTROL CHART SIGNAL: drifting or wearing? ",
      h("a", { href: `/charts?station=${encodeURIComponent(sid)}`, "data-role": "charts" }, "see its charts")),
    ...got.flags.map((f) => h("div", { class: "flag", "data-check": f.check, "data-rule": f.rule, title: f.text },
      f.summary)),
  ] : []));
}

// One look-up at a time; a request while one is under way asks again once it has answered.
let asking = false;
let askAgain = false;
async function refreshControl() {
  if (asking) {
    askAgain = true;
    return;
  }
  asking = true;
  try {
    const data = await getJSON("/api/control/flags");
    control.clear();
    for (const st of data.stations) control.set(st.station, st);
    for (const [sid, card] of cards) showControl(card, sid);
  } catch (err) {
    // no charts for now (no results directory yet): the cards stay as they are
  } finally {
    asking = false;
    if (askAgain) {
      askAgain = false;
      refreshControl();
    }
  }
}

const STATUS = { idle: "idle", starting: "starting…", running: "running", fitting: "routine done, fitting…", filing: "fitted, filing…",
  done: "done", failed: "run failed", aborted: "ABORTED" };

function update(card, st) {
  const { parts, form, root } = card;
  const gone = st.alive === false;
  root.classList.toggle("gone", gone);
  parts.alive.textContent = st.alive === null ? "UNKNOWN" : (gone ? "GONE" : "ALIVE");
  parts.alive.className = `alive ${gone || st.alive === null ? "no" : "yes"}`;
  const s = st.state;
  const degraded = s && s.health === "degraded";
  parts.degraded.hidden = !degraded;
  parts.degraded.textContent = degraded ? `DEGRADED: ${s.degraded_reason}` : "";
  let run = STATUS[st.run_status] || st.run_status;
  if (st.run_reason && ["failed", "aborted"].includes(st.run_status)) run += `: ${st.run_reason}`;
  // a gone station's last state is stale: no step, no phase, no "(moving)"; the solver's word on its
  // run still counts, after the GONE line
  if (s && s.run_id && !gone) run += ` · step ${s.step + 1}/${s.steps} · ${s.phase}`;
  if (gone) {
    const lost = ["starting", "running"].includes(st.run_status);
    run = `STATION GONE (not on the bus)${lost ? ": its run is lost" : ""}${st.run_status === "idle" || lost ? "" : ` · ${run}`}`;
  }
  parts.run.textContent = `${run}${st.run_id ? ` · run ${st.run_id}` : ""}`;
  parts.run.dataset.status = st.run_status;
  parts.bar.style.width = `${Math.round((s ? s.progress : 0) * 100)}%`;
  parts.pose.textContent = s
    ? `pan ${deg(s.reported.pan_deg)}  roll ${deg(s.reported.roll_deg)}  tilt ${deg(s.reported.tilt_deg)}${s.moving && !gone ? "  (moving)" : ""}`
    : "no state yet";
  // units of the run the slots cannot place (a report names serials without slots): listed, so the
  // operator knows which to run again
  const shown = new Set(st.slots.map((x) => x.serial).filter(Boolean));
  const unplaced = (st.run_serials || []).filter((x) => !shown.has(x));
  parts.units.hidden = unplaced.length === 0;
  parts.units.textContent = unplaced.length ? `units of this run: ${unplaced.join(", ")}` : "";
  parts.slots.replaceChildren(...st.slots.map((slot) => {
    const why = slot.failed_checks.length ? slot.failed_checks.join(", ")
      : (["ERROR", "ABORTED", "FAIL"].includes(slot.verdict) ? slot.reasons.join("; ") : "");
    return h("div", { class: "slot", "data-slot": slot.slot, "data-verdict": slot.verdict || "" },
      h("span", {}, `slot ${slot.slot}`),
      h("span", { class: "serial" }, slot.serial || "— empty —"),
      slot.serial ? verdictBadge(slot.verdict) : h("span"),
      why ? h("div", { class: "why", "data-role": "why" }, why) : null);
  }));
  form.setSlots(st.slots.length);
  form.station = st;
  form.refresh();
}

watchLine((snap) => {
  health(snap);
  for (const st of snap.stations) {
    let card = cards.get(st.station);
    if (!card) {
      card = makeCard(st.station);
      cards.set(st.station, card);
      grid.append(card.root);
      showControl(card, st.station);
    }
    update(card, st);
    if (["done", "failed"].includes(st.run_status) && st.run_id && filed.get(st.station) !== st.run_id) {
      filed.set(st.station, st.run_id);
      refreshControl(); // its records are on file now: its charts have a new run
    }
  }
  empty.hidden = snap.stations.length > 0;
  empty.textContent = `No station of line ${snap.line} on the bus yet.`;
});
refreshControl();
