// The audit trail (engineers): who did what, when, from where, to what, and how it ended; newest first.
import { getJSON, h, health, watchLine } from "/static/common.js";

document.querySelector('[data-nav="audit"]').setAttribute("aria-current", "page");
const main = document.getElementById("main");
const params = new URLSearchParams(location.search);
const ACTIONS = ["", "login", "logout", "start", "abort", "home", "jog", "export", "user.add", "user.passwd", "user.remove"];
const user = h("input", { name: "user", value: params.get("user") || "", "data-filter": "user" });
const since = h("input", { name: "since", type: "date", value: params.get("since") || "", "data-filter": "since" });
const action = h("select", { name: "action", "data-filter": "action" },
  ACTIONS.map((a) => h("option", { value: a, selected: params.get("action") === a }, a || "any")));
const chain = h("span", { "data-role": "chain" });
const check = h("button", { type: "button", "data-role": "verify" }, "Check the chain");
const out = h("div", { "data-role": "audit" });
const form = h("form", { class: "filters", onsubmit: (e) => { e.preventDefault(); search(); } },
  h("label", {}, "user", user), h("label", {}, "action", action), h("label", {}, "since (date)", since),
  h("button", { type: "submit", class: "go" }, "Search"), check, chain);
main.append(h("h2", {}, "Audit trail"), form, out);

async function search() {
  const q = new URLSearchParams();
  for (const el of [user, action, since]) if (el.value) q.set(el.name, el.value.trim());
  history.replaceState(null, "", q.toString() ? `?${q}` : location.pathname);
  try {
    const data = await getJSON(`/api/audit?${q}`);
    out.replaceChildren(
      h("p", {}, `${data.rows.length} row(s)${data.rows.length === data.limit ? ` (the newest ${data.limit})` : ""}`),
      h("table", { "data-role": "rows" },
        h("tr", {}, ["#", "time (UTC)", "user", "role", "from", "action", "target", "outcome", "detail"].map((t) => h("th", {}, t))),
        data.rows.map((r) => h("tr", { "data-seq": r.seq, "data-action": r.action, "data-outcome": r.outcome },
          [r.seq, r.at.replace("T", " ").slice(0, 19), r.user, r.role, r.source, r.action, r.target, r.outcome, r.detail]
            .map((x, i) => h("td", { class: i === 7 && !["ok"].includes(r.outcome) ? "fail" : null }, String(x)))))));
  } catch (err) {
    out.replaceChildren(h("p", { class: "error", "data-role": "error" }, err.message));
  }
}

check.addEventListener("click", async () => {
  try {
    const c = await getJSON("/api/audit/verify");
    chain.textContent = c.ok ? `chain holds: ${c.rows} rows, head ${c.head_seq}:${c.head_hash.slice(0, 16)}…`
      : `CHAIN BROKEN at row ${c.broken_at}: ${c.reason}`;
    chain.className = c.ok ? "reply" : "reply bad";
  } catch (err) {
    chain.textContent = err.message;
    chain.className = "reply bad";
  }
});
search();
watchLine(health); // the header shows the services' health on every page
