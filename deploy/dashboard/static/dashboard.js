// The dashboard page: one websocket, frames of deltas from deploy/dashboard/feed.py.
"use strict";

const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";
const CLASS_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
  "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];

const page = {
  hello: null,
  circles: new Map(),  // agent id -> its circle on the grid
  series: [[], [], []],  // steps, SI, moves
  load: [],  // {step, by: {class: [msgs, bytes, recv msgs, recv bytes, dropped]}}
  classes: [],
  charts: {},
  procs: [],
  killing: new Set(),  // agents whose kill was asked
  clock: 0,  // server time - page time, seconds
};

const ws = new WebSocket(`ws://${location.host}/ws`);
ws.onopen = () => status("live", "live");
ws.onclose = () => status(page.report ? "ended: the dashboard has stopped" :
  "disconnected: the dashboard has stopped (reload to reconnect)", "gone");
ws.onmessage = (e) => apply(JSON.parse(e.data));

function status(text, kind) {
  const s = $("status");
  s.textContent = text;
  s.className = kind;
}

function send(request) {
  if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(request));
}

function apply(f) {
  if (f.now !== undefined) page.clock = f.now - Date.now() / 1000;
  if (f.hello) hello(f.hello);
  if (f.target) target(f.target);
  if (f.agents) grid(f);
  if (f.pheromone) medium(f.pheromone);
  if (f.series) series(f.series);
  if (f.load) load(f.load);
  if (f.procs) procs(f.procs);
  if (f.notes) notes(f.notes);
  if (f.final) final(f.final);
  if (f.report) report(f.report);
  if (f.dropped !== undefined) $("dropped").textContent = f.dropped;
}

function hello(h) {
  page.hello = h;
  $("shape").textContent = h.shape;
  $("steps").textContent = h.steps;
  const svg = $("grid");
  svg.setAttribute("viewBox", `0 0 ${h.cols} ${h.rows}`);
  const board = $("board");
  board.style.aspectRatio = `${h.cols} / ${h.rows}`;
  const canvas = $("medium");
  canvas.width = h.cols;
  canvas.height = h.rows;
  cells(null);
  page.charts.si = chart($("si-chart"), "SI", [{label: "SI", stroke: "#2ca02c", width: 2}], [0, 1]);
  page.charts.moves = chart($("moves-chart"), "moves per step", [{label: "moves", stroke: "#1f77b4"}]);
}

// A change of target (swarmctl shape, run_swarm --then): the grid's background is the new shape.
function target(t) {
  page.hello.shape = t.shape;
  page.hello.labeled = t.labeled;
  $("shape").textContent = t.shape;
  cells(null);  // the pheromone map, when shown, comes with the step
}

function chart(el, title, lines, range) {
  const opts = {
    title, width: el.clientWidth || 480, height: 170,
    scales: {x: {time: false}, y: range ? {range} : {}},
    axes: [{label: "step"}, {}],
    series: [{label: "step"}, ...lines],
    legend: {live: false},
  };
  return new uPlot(opts, [[], ...lines.map(() => [])], el);
}

function grid(f) {
  $("step").textContent = f.step;
  $("agents-count").textContent = f.agents.length;
  if (f.done) status("run over", "over");
  const svg = $("grid");
  const now = new Set();
  for (const [id, r, c, code] of f.agents) {
    now.add(id);
    let dot = page.circles.get(id);
    if (!dot) {
      dot = document.createElementNS(SVG, "circle");
      dot.setAttribute("r", 0.38);
      dot.dataset.id = id;
      const tip = document.createElementNS(SVG, "title");
      dot.appendChild(tip);
      svg.appendChild(dot);
      page.circles.set(id, dot);
    }
    dot.setAttribute("cx", c + 0.5);
    dot.setAttribute("cy", r + 0.5);
    dot.setAttribute("class", `agent ${code}`);
    dot.firstChild.textContent = `agent ${id} at (${r}, ${c})`;
  }
  for (const [id, dot] of page.circles) {
    if (!now.has(id)) {
      dot.remove();
      page.circles.delete(id);
    }
  }
}

// The grid's cells, one canvas pixel each: the target shape, and the pheromone map over it.
function cells(values) {
  const h = page.hello;
  const ctx = $("medium").getContext("2d");
  const img = ctx.createImageData(h.cols, h.rows);
  const top = values ? Math.max(...values, 1e-9) : 1;
  for (let i = 0; i < h.rows * h.cols; i++) {
    const base = h.labeled[i] === "1" ? [255, 233, 168] : [255, 255, 255];
    const a = values ? Math.sqrt(Math.max(values[i], 0) / top) * 0.85 : 0;  // sqrt: faint trails show
    const rgb = base.map((x, k) => Math.round(x * (1 - a) + [110, 50, 190][k] * a));
    img.data.set([...rgb, 255], 4 * i);
  }
  ctx.putImageData(img, 0, 0);
}

function medium(values) {
  if (page.hello && $("show-pheromone").checked) cells(values);
}

$("show-pheromone").onchange = (e) => {
  if (!e.target.checked && page.hello) cells(null);
  send({op: "pheromone", on: e.target.checked});
};

function series(points) {
  for (const [step, si, moves] of points) {
    page.series[0].push(step);
    page.series[1].push(si);
    page.series[2].push(moves);
  }
  const [steps, si, moves] = page.series;
  $("si").textContent = si.length ? si[si.length - 1].toFixed(3) : "-";
  $("si").dataset.first = si.length ? si[0] : "";
  $("moves").textContent = moves.reduce((a, b) => a + b, 0);
  const now = performance.now() / 1000, last = steps[steps.length - 1];
  if (!page.rate) page.rate = {t: now, step: last};  // steps/s as this page saw them come
  else if (now - page.rate.t > 0.5) $("rate").textContent = ((last - page.rate.step) / (now - page.rate.t)).toFixed(1);
  if (page.charts.si) {
    page.charts.si.setData([steps, si]);
    page.charts.moves.setData([steps, moves]);
  }
}

function load(points) {
  page.load.push(...points);
  const known = new Set(page.classes);
  const fresh = points.flatMap((p) => Object.keys(p.by)).filter((c) => !known.has(c));
  if (fresh.length || !page.charts.load) {
    page.classes = [...new Set([...page.classes, ...fresh])].sort();
    loadChart();
  }
  drawLoad();
}

function loadChart() {
  const el = $("load-chart");
  if (page.charts.load) page.charts.load.destroy();
  const lines = page.classes.map((c, i) => ({label: c, stroke: CLASS_COLOURS[i % CLASS_COLOURS.length]}));
  page.charts.load = chart(el, "", lines);
  page.charts.load.root.querySelector(".u-legend").style.display = "";
}

function drawLoad() {
  if (!page.charts.load) return;
  const k = Number($("metric").value);
  const data = [page.load.map((p) => p.step)];
  for (const c of page.classes) data.push(page.load.map((p) => (p.by[c] ? p.by[c][k] : 0)));
  page.charts.load.setData(data);
}

$("metric").onchange = drawLoad;

function procs(rows) {
  page.procs = rows;
  const body = $("procs").tBodies[0];
  body.replaceChildren(...rows.map(procRow));
}

function cell(text) {
  const td = document.createElement("td");
  td.textContent = text;
  return td;
}

function procRow(p) {
  const tr = document.createElement("tr");
  tr.dataset.process = p.process;
  tr.dataset.pid = p.pid;
  tr.className = p.state;
  const seen = p.seen ? `${Math.max(0, Date.now() / 1000 + page.clock - p.seen).toFixed(1)} s ago` : "-";
  tr.append(
    cell(p.process), cell(p.pid ?? "-"), cell(p.host || "?"),
    cell(p.pss_mb != null ? p.pss_mb.toFixed(1) : "-"),
    cell(p.cpu_pct != null ? p.cpu_pct.toFixed(0) : "-"),
    cell(p.state), cell(seen),
  );
  const td = document.createElement("td");
  if (p.role === "agent") {
    const b = document.createElement("button");
    b.className = "kill";
    b.dataset.id = p.id;
    b.textContent = page.killing.has(p.id) ? "killing…" : "kill";
    b.disabled = page.killing.has(p.id);
    b.onclick = () => {
      page.killing.add(p.id);
      b.disabled = true;
      b.textContent = "killing…";
      send({op: "kill", id: p.id});
    };
    td.append(b);
  }
  tr.append(td);
  return tr;
}

$("add-button").onclick = () => {
  const text = $("add-count").value, count = Number(text);
  if (text !== "" && Number.isInteger(count) && count >= 1 && count <= 1000) send({op: "add", count});
  else notes([`add: ${JSON.stringify(text)} is not a number of agents from 1 to 1000`]);
};

function notes(lines) {
  const list = $("notes");
  for (const line of lines) {
    const li = document.createElement("li");
    li.textContent = line;
    list.prepend(li);
  }
}

function final(f) {
  status("run over", "over");  // also a run stopped before its last tick (no done tick)
  $("end").hidden = false;
  const si = f.si != null ? f.si.toFixed(4) : "-";
  const rate = f.steps_per_s != null ? f.steps_per_s.toFixed(1) : "-";
  $("final").textContent = `Step ${f.step}: SI ${si}, ${f.moves} moves, ${f.agents} agents, ${rate} steps/s (as the ticks told it).`;
}

function report(r) {
  page.report = r;
  $("end").hidden = false;
  $("report").hidden = false;
  const rep = r.report;
  const ml = rep.message_load || {};
  const rows = [
    ["shape / method / seed", `${rep.shape} / ${rep.method} / ${rep.seed}`],
    ["final SI", rep.final_si != null ? rep.final_si.toFixed(4) : "-"],
    ["moves", rep.total_moves],
    ["agents (start → end)", `${rep.agents} → ${rep.final_agents}`],
    ["steps/s", rep.steps_per_s != null ? rep.steps_per_s.toFixed(2) : "-"],
    ["messages / bytes per agent-step", `${(ml.messages_per_agent_step || 0).toFixed(2)} / ${(ml.bytes_per_agent_step || 0).toFixed(0)}`],
    ["timeline entries", (rep.timeline || []).length],
    ["ended", rep.ended],
  ];
  $("report-table").tBodies[0].replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement("tr");
    tr.append(cell(k), cell(v));
    return tr;
  }));
  // a link that still works once the dashboard has stopped: the JSON is in the page
  const blob = new Blob([JSON.stringify(rep, null, 1)], {type: "application/json"});
  $("report-link").href = URL.createObjectURL(blob);
  $("report-path").textContent = r.path;
}

setInterval(() => { if (page.procs.length) procs(page.procs); }, 1000);  // "last seen" ages
