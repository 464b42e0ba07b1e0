// Shared by every page of the console: DOM helper, JSON requests, the live line stream, verdict badges.

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") el.className = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k === "text") el.textContent = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

// What the logged-in account's role may do (the server says it on the page; it checks again on every request).
const PERMISSIONS = new Set((document.body.dataset.permissions || "").split(" ").filter(Boolean));
export function may(action) {
  return PERMISSIONS.has(action);
}

// The session ended (idle, logged out elsewhere, the account removed): back to the login page, then here.
function toLogin() {
  location.assign(`/login?ended=1&next=${encodeURIComponent(location.pathname + location.search)}`);
}

export async function getJSON(url) {
  const r = await fetch(url, { headers: { Accept: "application/json" } });
  if (r.status === 401) toLogin();
  const body = await r.json().catch(() => ({ error: `${r.status} ${r.statusText}` }));
  if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
  return body;
}

// POST JSON; the action header marks a request made by the console's own pages.
export async function postJSON(url, payload) {
  const r = await fetch(url, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Linecal-Console": "1" },
    body: JSON.stringify(payload),
  });
  if (r.status === 401) toLogin();
  const body = await r.json().catch(() => ({ error: `${r.status} ${r.statusText}` }));
  if (!r.ok) throw new Error(body.error || `${r.status} ${r.statusText}`);
  return body;
}

// Calls onSnapshot with every line snapshot the server pushes; shows a banner while the stream is down.
export function watchLine(onSnapshot) {
  const banner = document.getElementById("disconnected");
  const source = new EventSource("/api/events");
  source.onmessage = (ev) => {
    if (banner) banner.hidden = true;
    onSnapshot(JSON.parse(ev.data));
  };
  source.onerror = () => {
    if (banner) banner.hidden = false;
    // an event stream cannot say why it failed: ask whether the session is still there
    fetch("/api/me").then((r) => { if (r.status === 401) toLogin(); }).catch(() => {});
  };
  return source;
}

export function verdictBadge(verdict, extra = "") {
  const v = verdict || "WAITING";
  return h("span", { class: `verdict verdict-${v.toLowerCase()}`, "data-verdict": v }, v, extra);
}

export function fmt(x, digits = 4) {
  if (x === null || x === undefined) return "–";
  if (typeof x !== "number") return String(x);
  const a = Math.abs(x);
  if (a !== 0 && (a < 1e-3 || a >= 1e5)) return x.toExponential(digits - 1);
  return x.toPrecision(digits).replace(/\.?0+$/, (m) => (m.includes(".") ? "" : m));
}

export function deg(x) {
  return x === null || x === undefined ? "–" : `${x.toFixed(1)}°`;
}

export function health(snapshot) {
  const el = document.getElementById("services");
  if (!el) return;
  const up = (ok, name) => h("span", { class: `service ${ok ? "up" : "down"}`, "data-service": name },
    `${name}: ${ok ? "UP" : "DOWN"}`);
  el.replaceChildren(up(snapshot.solver.alive, "solver"), up(snapshot.results.alive, "results"));
}
