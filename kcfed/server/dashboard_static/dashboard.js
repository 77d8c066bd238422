// kcfed live dashboard: polls GET api/status every second and redraws; read-only, no libraries.
"use strict";
(function () {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const headers = token ? { Authorization: "Bearer " + token } : {};
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                  "#7f7f7f", "#bcbd22", "#17becf"];
  let deadline = null, clockSkew = 0, lastVersion = -1;
  const $ = (id) => document.getElementById(id);

  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }
  function svg(tag, attrs) {
    const e = document.createElementNS("http://www.w3.org/2000/svg", tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    return e;
  }
  const fmt = (v) => (typeof v === "number" ? v.toFixed(3) : "");

  function renderClients(s) {
    const body = $("clients").querySelector("tbody");
    body.replaceChildren();
    let online = 0;
    const dp = s.clients.some((c) => typeof c.epsilon === "number");
    $("eps-head").hidden = !dp;
    for (const c of s.clients) {
      if (c.online) online++;
      const tr = el("tr", { "data-client": c.id, "data-online": String(!!c.online),
                            "data-pending": String(!!c.pending) });
      const name = el("td");
      name.append(el("span", { class: "dot" }), document.createTextNode(c.id));
      tr.append(name, el("td", {}, c.online ? (c.ready ? "yes" : "joining") : "no"),
                el("td", {}, c.cluster ?? ""),
                el("td", c.tag === 0 ? { class: "tag0" } : {}, c.tag === 0 ? "0 (new)" : (c.tag ?? "")),
                el("td", {}, fmt(c.accuracy)), el("td", {}, fmt(c.best)),
                el("td", {}, c.last_round ?? ""));
      if (dp) tr.append(el("td", { class: "epsilon" }, fmt(c.epsilon)));
      body.append(tr);
    }
    $("clients-count").textContent = online + " online of " + s.clients.length + " seen";
    $("clients").setAttribute("data-online-count", String(online));
  }

  function renderChart(s) {
    const chart = $("chart"), legend = $("legend");
    chart.replaceChildren();
    legend.replaceChildren();
    const W = 640, H = 240, L = 40, R = 10, T = 10, B = 26;
    const n = Math.max(s.server.num_rounds || 1, ...s.rounds.map((r) => r.round), 1);
    const x = (r) => L + ((r - 1) / Math.max(n - 1, 1)) * (W - L - R);
    const y = (a) => T + (1 - a) * (H - T - B);
    for (let a = 0; a <= 1.0001; a += 0.25) {
      chart.append(svg("line", { class: "grid", x1: L, x2: W - R, y1: y(a), y2: y(a) }));
      const t = svg("text", { x: 4, y: y(a) + 4 }); t.textContent = a.toFixed(2); chart.append(t);
    }
    chart.append(svg("line", { class: "axis", x1: L, x2: L, y1: T, y2: H - B }));
    chart.append(svg("line", { class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B }));
    const step = Math.max(1, Math.ceil(n / 12));
    for (let r = 1; r <= n; r += step) {
      const t = svg("text", { x: x(r) - 3, y: H - 8 }); t.textContent = r; chart.append(t);
    }
    Object.entries(s.clusters).forEach(([name, pts], i) => {
      const color = COLORS[i % COLORS.length];
      const d = pts.map((p, j) => (j ? "L" : "M") + x(p[0]).toFixed(1) + " " + y(p[1]).toFixed(1)).join(" ");
      chart.append(svg("path", { d, fill: "none", stroke: color, "stroke-width": 2, "data-cluster": name }));
      for (const p of pts) chart.append(svg("circle", { cx: x(p[0]), cy: y(p[1]), r: 3, fill: color }));
      const item = el("span"); const sw = el("i"); sw.style.background = color;
      item.append(sw, document.createTextNode(name + (pts.length ? " " + fmt(pts[pts.length - 1][1]) : "")));
      legend.append(item);
    });
    chart.setAttribute("data-points", String(Object.values(s.clusters).reduce((a, p) => a + p.length, 0)));
  }

  function renderClusters(s) {
    const ul = $("clusters");
    ul.replaceChildren();
    const groups = {};
    for (const c of s.clients) if (c.cluster !== undefined && c.cluster !== null) (groups[c.cluster] ||= []).push(c);
    for (const [name, members] of Object.entries(groups)) {
      const li = el("li", { "data-cluster": name });
      li.append(el("b", {}, name + ": "));
      members.forEach((c, i) => {
        li.append(el("span", c.tag === 0 ? { class: "tag0" } : {}, c.id + (c.tag === 0 ? " (Tag 0)" : "")));
        if (i < members.length - 1) li.append(document.createTextNode(", "));
      });
      ul.append(li);
    }
    if (!ul.children.length) ul.append(el("li", { class: "muted" }, "no clusters yet"));
    $("new-base").textContent = s.new_base_models.length ? "new base models (KAM): " + s.new_base_models.join(", ") : "";
  }

  function renderProblems(s) {
    const body = $("failures").querySelector("tbody");
    body.replaceChildren();
    const rows = [...Object.entries(s.failures).map(([k, v]) => ["failure", k, v]),
                  ...Object.entries(s.rejections).map(([k, v]) => ["rejected", k, v])];
    for (const [kind, reason, count] of rows) {
      const tr = el("tr", { "data-reason": reason });
      tr.append(el("td", {}, kind), el("td", {}, reason), el("td", {}, count));
      body.append(tr);
    }
    if (!rows.length) {
      const tr = el("tr");
      tr.append(el("td", { colspan: 3, class: "muted" }, "none"));
      body.append(tr);
    }
  }

  function renderEvents(s) {
    const ol = $("events");
    ol.replaceChildren();
    for (const e of s.events) {
      const t = new Date(e.time * 1000).toLocaleTimeString();
      ol.append(el("li", { "data-kind": e.kind }, t + "  " + e.text));
    }
  }

  function render(s) {
    clockSkew = s.now * 1000 - Date.now();
    const srv = s.server;
    $("federation").textContent = s.federation;
    const state = s.finished ? "finished" : (srv.state || "waiting");
    $("state").textContent = state;
    $("state").setAttribute("data-state", state);
    $("round").textContent = srv.round ?? "–";
    $("round").setAttribute("data-round", String(srv.round ?? 0));
    $("round").setAttribute("data-completed", String(s.rounds.length ? s.rounds[s.rounds.length - 1].round : 0));
    $("num-rounds").textContent = srv.num_rounds ?? "–";
    $("round-bar").style.width = (srv.num_rounds ? (100 * (s.rounds.length ? s.rounds[s.rounds.length - 1].round : 0) / srv.num_rounds) : 0) + "%";
    $("phase").textContent = s.finished ? "done" : (srv.phase || "–");
    $("strategy").textContent = s.strategy || "–";
    const pending = s.clients.filter((c) => c.pending).map((c) => c.id);
    $("pending").textContent = pending.length ? pending.join(", ") : "nobody";
    const eps = $("dp-epsilon");
    eps.hidden = typeof s.dp_epsilon !== "number";
    eps.textContent = eps.hidden ? "" : "DP epsilon spent (server, all rounds composed) " + fmt(s.dp_epsilon);
    deadline = srv.deadline && !s.finished ? srv.deadline * 1000 : null;
    renderClients(s); renderChart(s); renderClusters(s); renderProblems(s); renderEvents(s);
    tick();
  }

  function tick() {
    const d = $("deadline");
    if (deadline === null) { d.textContent = "no deadline"; return; }
    const left = Math.max(0, (deadline - (Date.now() + clockSkew)) / 1000);
    d.textContent = "deadline in " + left.toFixed(0) + " s (" + new Date(deadline - clockSkew).toLocaleTimeString() + ")";
  }

  async function poll() {
    try {
      const res = await fetch("api/status", { headers, cache: "no-store" });
      if (!res.ok) throw new Error("HTTP " + res.status + (res.status === 401 ? ": open the page with ?token=…" : ""));
      const s = await res.json();
      if (s.version !== lastVersion) { lastVersion = s.version; render(s); }
      $("updated").textContent = "updated " + new Date().toLocaleTimeString();
      document.body.setAttribute("data-version", String(s.version));
    } catch (err) {
      $("state").textContent = "unreachable";
      $("state").setAttribute("data-state", "unreachable");
      $("updated").textContent = String(err.message || err);
    }
  }
  poll();
  setInterval(poll, 1000);
  setInterval(tick, 1000);
})();
