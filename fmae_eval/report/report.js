// fmae report: sortable tables (click a heading), one metric's pivot tables shown at a time (a metric's button
// switches every section of its task), run toggles, the worst tables' filters, and the drill-down: a worst-table
// row or a gallery picture opens its scene, drawn into SVG from FMAE_DATA (the page's embedded scenes, defined
// just above this script by fmae_eval/report/drill.py; a page of several tasks has a part per task, and the
// element ids and scene keys of each part after the first start with its prefix). No dependencies.
"use strict";
(function () {
  function cellKey(row, index) {
    const cell = row.cells[index];
    if (!cell) return { num: false, text: "" };
    const value = cell.dataset.value;
    if (value !== undefined && value !== "" && !isNaN(Number(value))) return { num: true, value: Number(value) };
    return { num: false, text: cell.textContent.trim().toLowerCase() };
  }

  function sortTable(table, index, header) {
    const body = table.tBodies[0];
    const ascending = header.getAttribute("aria-sort") !== "ascending";
    for (const th of table.tHead.rows[0].cells) th.removeAttribute("aria-sort");
    header.setAttribute("aria-sort", ascending ? "ascending" : "descending");
    const rows = Array.from(body.rows).map((row, position) => ({ row, position, key: cellKey(row, index) }));
    rows.sort((a, b) => {
      let order;
      if (a.key.num && b.key.num) order = a.key.value - b.key.value;
      else if (a.key.num !== b.key.num) order = a.key.num ? -1 : 1;
      else order = a.key.text.localeCompare(b.key.text);
      return (ascending ? order : -order) || a.position - b.position;
    });
    for (const item of rows) body.appendChild(item.row);
  }

  for (const table of document.querySelectorAll("table.sortable")) {
    Array.from(table.tHead.rows[0].cells).forEach((header, index) => {
      const button = header.querySelector("button");
      if (button) button.addEventListener("click", () => sortTable(table, index, header));
    });
  }

  // a tab switches the views of its group (data-group: a metric family's section; none: the slices' sections)
  // within its task's part of the page (the family tables, outside every part: the whole page)
  function showMetric(metric, group, within) {
    const inGroup = (element) => (element.dataset.group || "") === group;
    for (const view of within.querySelectorAll(".pivot-view")) {
      if (inGroup(view)) view.hidden = view.dataset.metric !== metric;
    }
    for (const tab of within.querySelectorAll(".metric-tab")) {
      if (inGroup(tab)) tab.setAttribute("aria-pressed", tab.dataset.metric === metric ? "true" : "false");
    }
  }
  for (const tab of document.querySelectorAll(".metric-tab")) {
    tab.addEventListener("click", () => showMetric(tab.dataset.metric, tab.dataset.group || "",
                                                   tab.closest(".task") || document));
  }

  // ---- run toggles: one state for the whole page (gallery layers, drill-down paths, distribution lines) ----
  const hiddenRuns = new Set();
  function applyToggles() {
    for (const toggle of document.querySelectorAll("input.run-toggle")) toggle.checked = !hiddenRuns.has(toggle.dataset.run);
    for (const path of document.querySelectorAll(".card img.layer[data-run], #drill-scene g.run[data-run], " +
                                                 "svg.dist path[data-run]")) {
      path.classList.toggle("run-off", hiddenRuns.has(path.dataset.run));
    }
  }
  document.addEventListener("change", (event) => {
    const toggle = event.target;
    if (!toggle.classList || !toggle.classList.contains("run-toggle")) return;
    if (toggle.checked) hiddenRuns.delete(toggle.dataset.run); else hiddenRuns.add(toggle.dataset.run);
    applyToggles();
  });

  // ---- each worst table's filter: city, object type, a scenario id substring ----
  const worstTables = Array.from(document.querySelectorAll("table[id$='worst-table']"));
  const prefixOf = (element) => (element && element.dataset.prefix) || "";
  for (const table of worstTables) {
    const prefix = prefixOf(table);
    const [filterCity, filterType, filterId, filterCount] = ["city", "type", "id", "count"]
      .map(name => document.getElementById(`${prefix}worst-${name}`));
    const applyFilter = () => {
      const city = filterCity.value, type = filterType.value, id = filterId.value.trim().toLowerCase();
      let shown = 0;
      const rows = Array.from(table.tBodies[0].rows);
      for (const row of rows) {
        const keep = (!city || row.dataset.city === city) && (!type || row.dataset.type === type) &&
          (!id || row.dataset.scenario.toLowerCase().includes(id));
        row.hidden = !keep;
        if (keep) shown += 1;
      }
      filterCount.textContent = `${shown} of ${rows.length} rows shown`;
    };
    for (const control of [filterCity, filterType]) control.addEventListener("change", applyFilter);
    filterId.addEventListener("input", applyFilter);
    applyFilter();
  }

  // ---- the drill-down: a scene drawn into SVG from the embedded data ----
  const DATA = typeof FMAE_DATA === "undefined" ? { runs: [], sections: [], scenes: {}, units: { map: 10, path: 100 } }
    : FMAE_DATA;
  const SVG = "http://www.w3.org/2000/svg";
  const SIZE = 640; // pixels of the drawn square
  const COLORS = { truth: "#d62728", history: "#1a1a1a", agent: "#8f8f8f", drivable: "#ececec", lane: "#dadada",
                   centerline: "#b8b8b8" };
  const box = document.getElementById("lightbox");
  const drillScene = document.getElementById("drill-scene");
  const drillSide = document.getElementById("drill-side");
  const zoomButton = document.getElementById("drill-zoom");
  let order = [], at = -1, zoomed = false;

  function decode(codes, unit) { // delta-coded integers -> [[x, y], ...] metres from the view's centre
    const points = [];
    let x = 0, y = 0;
    for (let i = 0; i + 1 < codes.length; i += 2) {
      x += codes[i]; y += codes[i + 1];
      points.push([x / unit, y / unit]);
    }
    return points;
  }
  function element(name, attrs, parent) {
    const node = document.createElementNS(SVG, name);
    for (const [key, value] of Object.entries(attrs)) node.setAttribute(key, value);
    if (parent) parent.appendChild(node);
    return node;
  }
  function pathData(points) {
    return points.map((p, i) => `${i ? "L" : "M"}${p[0].toFixed(2)},${(-p[1]).toFixed(2)}`).join("");
  }
  function line(parent, points, attrs) {
    if (points.length < 2) return null;
    return element("path", { d: pathData(points), fill: "none", "vector-effect": "non-scaling-stroke",
                             "stroke-linecap": "round", "stroke-linejoin": "round", ...attrs }, parent);
  }
  function dot(parent, p, radiusPx, scale, attrs) {
    return element("circle", { cx: p[0], cy: -p[1], r: radiusPx * scale, ...attrs }, parent);
  }
  function star(parent, p, radiusPx, scale, attrs) {
    const points = [];
    for (let i = 0; i < 10; i += 1) {
      const r = (i % 2 ? 0.45 : 1) * radiusPx * scale, a = Math.PI / 2 + i * Math.PI / 5;
      points.push(`${(p[0] + r * Math.cos(a)).toFixed(3)},${(-p[1] - r * Math.sin(a)).toFixed(3)}`);
    }
    return element("polygon", { points: points.join(" "), ...attrs }, parent);
  }
  function fmt(value, digits) { return value === null || value === undefined ? "–" : Number(value).toFixed(digits); }
  function modeStyles(probabilities, marked) { // as fmae_eval.viz.draw.mode_styles: the most probable (a joint
    // forecast's: its best world, `marked`, as draw.world_styles) last, thickest
    const top = marked === null || marked === undefined ? probabilities.indexOf(Math.max(...probabilities)) : marked;
    const peak = Math.max(...probabilities) > 0 ? Math.max(...probabilities) : 1;
    return probabilities.map((p, mode) => ({ mode, p, top: mode === top,
                                              width: mode === top ? 2.6 : 1.2,
                                              alpha: mode === top ? 0.8 : 0.18 + 0.32 * p / peak }))
      .sort((a, b) => (a.top - b.top) || (a.p - b.p) || (a.mode - b.mode));
  }
  function futureBox(scene, paths) { // the square around the position now, the ground truth and the forecasts
    const pts = [...paths];
    if (!pts.length) return null;
    const xs = pts.map(p => p[0]), ys = pts.map(p => p[1]);
    const cx = (Math.min(...xs) + Math.max(...xs)) / 2, cy = (Math.min(...ys) + Math.max(...ys)) / 2;
    const half = Math.max((Math.max(...xs) - Math.min(...xs)) / 2, (Math.max(...ys) - Math.min(...ys)) / 2) + 2;
    return [cx, cy, Math.max(half, 3)];
  }
  function scaleBar(svg, extent) {
    const steps = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000].filter(s => s <= extent / 5);
    const length = steps.length ? steps[steps.length - 1] : 1;
    const px = length / extent * SIZE;
    const g = element("g", { class: "scale" }, svg);
    element("rect", { x: SIZE - px - 22, y: SIZE - 34, width: px + 14, height: 26, fill: "white", opacity: 0.85 }, g);
    element("rect", { x: SIZE - px - 15, y: SIZE - 16, width: px, height: 3, fill: "#1a1a1a" }, g);
    const label = element("text", { x: SIZE - px / 2 - 15, y: SIZE - 21, "text-anchor": "middle" }, g);
    label.textContent = `${length} m`;
  }

  function drawScene(scene) {
    const mapUnit = DATA.units.map, pathUnit = DATA.units.path;
    const histories = [scene.history, ...(scene.scored || [])].map(h => decode(h, pathUnit));
    const truths = (scene.truths || (scene.truth ? [scene.truth] : [])).map(t => decode(t, pathUnit));
    // each mode (a joint world) as one path per track it forecasts
    const forecasts = scene.forecasts.map(f => ({ ...f, modes: f.w ? f.w.map(w => w.map(m => decode(m, pathUnit)))
                                                                   : f.m.map(m => [decode(m, pathUnit)]) }));
    let cx = 0, cy = 0, half = scene.half;
    if (zoomed) {
      const now = histories.filter(h => h.length).map(h => h[h.length - 1]);
      const zoom = futureBox(scene, [...now, ...truths.flat(), ...forecasts.flatMap(f => f.modes.flat(2))]);
      if (zoom) [cx, cy, half] = zoom;
    }
    const scale = 2 * half / SIZE; // metres per pixel
    const svg = element("svg", { viewBox: `0 0 ${SIZE} ${SIZE}`, width: SIZE, height: SIZE, class: "scene",
                                 role: "img", "aria-label": `scenario ${scene.id}` });
    element("rect", { x: 0, y: 0, width: SIZE, height: SIZE, fill: "white" }, svg);
    const world = element("g", { transform: `scale(${1 / scale}) translate(${half - cx} ${half + cy})` }, svg);
    const map = element("g", { class: "map" }, world);
    for (const [polygon, centerline] of scene.lanes) {
      const outline = decode(polygon, mapUnit);
      if (outline.length > 2) element("path", { d: pathData(outline) + "Z", fill: COLORS.drivable, stroke: COLORS.lane,
                                                "stroke-width": 0.5, "vector-effect": "non-scaling-stroke" }, map);
    }
    for (const [, centerline] of scene.lanes) {
      line(map, decode(centerline, mapUnit), { stroke: COLORS.centerline, "stroke-width": 0.7,
                                               "stroke-dasharray": "4 3" });
    }
    const agents = element("g", { class: "agents" }, world);
    for (const codes of scene.agents) {
      const track = decode(codes, mapUnit);
      line(agents, track, { stroke: COLORS.agent, "stroke-width": 1.1, opacity: 0.8 });
      if (track.length) dot(agents, track[track.length - 1], 2.5, scale, { fill: COLORS.agent });
    }
    for (const history of histories) {
      line(world, history, { stroke: COLORS.history, "stroke-width": 2.2, class: "history" });
      if (history.length) dot(world, history[history.length - 1], 5, scale, { fill: "white", stroke: COLORS.history,
                                                                            "stroke-width": 1.4 * scale });
    }
    const word = scene.forecasts.some(f => f.w) ? "world" : "mode";
    for (const forecast of forecasts) {
      const run = DATA.runs[forecast.r];
      const group = element("g", { class: "run", "data-run": String(forecast.r) }, world);
      for (const style of modeStyles(forecast.p, forecast.best)) {
        for (const mode of forecast.modes[style.mode]) {
          const path = line(group, mode, { stroke: run.color, "stroke-width": style.width, opacity: style.alpha,
                                            class: style.top ? "mode top" : "mode" });
          if (path) {
            const title = element("title", {}, path);
            title.textContent = `${run.name} · ${word} ${style.mode} · p ${fmt(style.p, 3)} · final error ` +
              `${fmt(forecast.fde[style.mode], 2)} m${style.top ? (forecast.w ? " · the best" : " · most probable") : ""}`;
          }
          if (mode.length) {
            dot(group, mode[mode.length - 1], style.top ? 4 : 2, scale, style.top
              ? { fill: run.color, stroke: "white", "stroke-width": 1.2 * scale }
              : { fill: run.color, opacity: style.alpha });
          }
        }
      }
    }
    if (truths.length) { // above every forecast, with a white halo
      const g = element("g", { class: "truth" }, world);
      for (const truth of truths) {
        line(g, truth, { stroke: "white", "stroke-width": 4.2 });
        line(g, truth, { stroke: COLORS.truth, "stroke-width": 2.2 });
      }
      for (const truth of truths) {
        if (truth.length) star(g, truth[truth.length - 1], 8, scale, { fill: COLORS.truth, stroke: "white",
                                                                       "stroke-width": 0.9 * scale });
      }
    }
    element("rect", { x: 0.5, y: 0.5, width: SIZE - 1, height: SIZE - 1, fill: "none", stroke: "#bbbbbb" }, svg);
    scaleBar(svg, 2 * half);
    return svg;
  }

  const SIDE_FIRST = ["minFDE6", "minADE6", "MR6"]; // a single-agent scene's first columns, as the worst table's
  function sideTable(scene) {
    const section = DATA.sections[scene.s] || { metrics: SIDE_FIRST, fde: "minFDE6", forecast: "mode" };
    const first = section.metrics.filter(m => SIDE_FIRST.includes(m));
    const metrics = [...first, ...section.metrics.filter(m => !first.includes(m))];
    const head = `<tr><th>run</th>${metrics.map(m => `<th class="num">${m}</th>`).join("")}</tr>`;
    const text = (s) => { const span = document.createElement("span"); span.textContent = s; return span.innerHTML; };
    const rows = scene.forecasts.map(f => {
      const run = DATA.runs[f.r];
      return `<tr data-run="${f.r}"><td class="run"><span class="swatch" style="background:${run.color}"></span>` +
        `${text(run.name)}</td>${metrics.map(m => `<td class="num" data-metric="${m}" data-value="${f.metrics[m] ?? ""}">` +
        `${fmt(f.metrics[m], m.startsWith("MR") ? 0 : 3)}</td>`).join("")}</tr>`;
    }).join("");
    const modes = scene.forecasts.map(f => {
      const run = DATA.runs[f.r];
      const ranked = f.p.map((p, mode) => ({ p, mode })).sort((a, b) => b.p - a.p || a.mode - b.mode);
      const best = f.best !== undefined && f.best !== null ? f.best : f.fde.indexOf(Math.min(...f.fde.filter(v => v !== null)));
      const items = ranked.map(({ p, mode }) => `<tr><td>${mode}</td><td class="num">${fmt(p, 3)}</td>` +
        `<td class="num">${fmt(f.fde[mode], 2)}</td><td>${mode === best ? `best (${text(section.fde)})` : ""}</td></tr>`).join("");
      const word = f.w ? "world" : "mode", error = f.w ? "average final error (m)" : "final error (m)";
      return `<div class="modes" data-run="${f.r}"><h4><span class="swatch" style="background:${run.color}"></span>` +
        `${text(run.name)}: ${f.p.length} ${text(section.forecast)}${f.p.length === 1 ? "" : "s"}</h4><table class="mini"><thead><tr><th>${word}</th><th class="num">` +
        `probability</th><th class="num">${error}</th><th></th></tr></thead><tbody>${items}</tbody></table></div>`;
    }).join("");
    const mine = section.runs || DATA.runs.map(r => r.name);
    const missing = DATA.runs.map((r, i) => i).filter(i => mine.includes(DATA.runs[i].name) &&
      !scene.forecasts.some(f => f.r === i)).map(i => text(DATA.runs[i].name));
    return `<table class="mini drill-metrics"><thead>${head}</thead><tbody>${rows}</tbody></table>` +
      (missing.length ? `<p class="note">No forecast of this scenario from ${missing.join(", ")}.</p>` : "") +
      modes + `<p class="note">Draw it as a figure: <code>fmae viz scenario --scenario ${text(scene.id)}` +
      `${mine.map(name => ` --run ${text(name)}`).join("")}</code></p>`;
  }

  function showScene(key) {
    const scene = DATA.scenes[key];
    document.getElementById("drill-id").textContent = scene ? scene.id : key;
    const meta = document.getElementById("drill-meta");
    if (!scene) {
      meta.textContent = "its scene is not in this page (--drill-rows): draw it with fmae viz scenario";
      drillScene.replaceChildren();
      drillSide.replaceChildren();
    } else {
      const tracks = scene.scored ? `${scene.scored.length + 1} scored tracks` : "";
      meta.textContent = [scene.rank ? `#${scene.rank} worst` : "", scene.city, scene.type, scene.trajectory,
                          `source ${scene.source}`, `focal track ${scene.focal}`, tracks].filter(Boolean).join(" · ");
      drillScene.replaceChildren(drawScene(scene));
      drillSide.innerHTML = sideTable(scene);
      for (const label of document.querySelectorAll(".drill .run-toggles label[data-section]")) {
        label.hidden = label.dataset.section !== String(scene.s); // the toggles of the scene's section
      }
    }
    box.dataset.scenario = key;
    applyToggles();
  }
  function openDrill(id, sequence) {
    order = sequence && sequence.includes(id) ? sequence : [id];
    at = order.indexOf(id);
    showScene(id);
    box.hidden = false;
    document.getElementById("drill-close").focus({ preventScroll: true });
  }
  function closeDrill() { box.hidden = true; }
  function step(by) {
    if (!order.length) return;
    at = (at + by + order.length) % order.length;
    showScene(order[at]);
  }
  for (const table of worstTables) {
    const prefix = prefixOf(table);
    const visibleRows = () => Array.from(table.tBodies[0].rows)
      .filter(r => !r.hidden && r.classList.contains("drill-row")).map(r => prefix + r.dataset.scenario);
    table.tBodies[0].addEventListener("click", (event) => {
      const row = event.target.closest("tr.drill-row");
      if (row && !window.getSelection().toString()) openDrill(prefix + row.dataset.scenario, visibleRows());
    });
    table.tBodies[0].addEventListener("keydown", (event) => {
      const row = event.target.closest("tr.drill-row");
      if (row && event.key === "Enter") openDrill(prefix + row.dataset.scenario, visibleRows());
    });
  }
  // a card's id: its section's prefix, then scenario-<its scenario id>; its scene's key: the prefix and the id
  const cardKey = (card) => {
    const prefix = prefixOf(card.closest(".gallery"));
    return prefix + card.id.slice(prefix.length + "scenario-".length);
  };
  for (const gallery of document.querySelectorAll(".gallery")) {
    const cards = Array.from(gallery.querySelectorAll("figure.card[id*='scenario-']"));
    const section = Array.from((gallery.closest(".task") || document).querySelectorAll("figure.card[id*='scenario-']"));
    for (const card of cards) {
      card.addEventListener("click", (event) => {
        if (event.target.tagName === "IMG") openDrill(cardKey(card), section.map(cardKey));
      });
    }
  }
  box.addEventListener("click", (event) => { if (event.target === box) closeDrill(); });
  document.getElementById("drill-close").addEventListener("click", closeDrill);
  document.getElementById("drill-prev").addEventListener("click", () => step(-1));
  document.getElementById("drill-next").addEventListener("click", () => step(1));
  zoomButton.addEventListener("click", () => {
    zoomed = !zoomed;
    zoomButton.setAttribute("aria-pressed", zoomed ? "true" : "false");
    if (box.dataset.scenario) showScene(box.dataset.scenario);
  });
  document.addEventListener("keydown", (event) => {
    if (box.hidden) return;
    if (event.key === "Escape") closeDrill();
    else if (event.key === "ArrowRight") step(1);
    else if (event.key === "ArrowLeft") step(-1);
  });
})();
