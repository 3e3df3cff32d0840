// The side panel: one entry per robot (colour, visibility checkbox, status), fleet totals.

import { formatAge, formatBytes } from "./geometry.js";

/** Creates the element tree `tag` with attributes and children. */
function el(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [name, value] of Object.entries(attributes)) node.setAttribute(name, value);
  node.append(...children);
  return node;
}

function definitions(pairs) {
  const fragment = document.createDocumentFragment();
  for (const [term, value] of pairs) fragment.append(el("dt", {}, term), el("dd", {}, value));
  return fragment;
}

/**
 * Shows `robots` (from `/api/v1/map`) in the list `ul`, with `statuses` (id → the body of
 * `/api/v1/robots/{id}` plus `fetched_ms`, the time it was fetched), `live` (id → whether
 * the event stream says it is live), colours from `colourOf`, and a checkbox per robot that
 * calls `onToggle(id, visible)`. Entries are kept across calls so that checkboxes keep
 * their state.
 */
export function renderRobots(ul, robots, statuses, live, colourOf, hidden, onToggle, nowMs) {
  const wanted = new Set(robots.map((r) => r.id));
  for (const item of [...ul.children]) {
    if (!wanted.has(item.dataset.robotId)) item.remove();
  }
  robots.forEach((robot, index) => {
    let item = ul.querySelector(`li[data-robot-id="${CSS.escape(robot.id)}"]`);
    if (!item) {
      const checkbox = el("input", { type: "checkbox", title: "show on the map" });
      checkbox.checked = !hidden.has(robot.id);
      checkbox.addEventListener("change", () => onToggle(robot.id, checkbox.checked));
      item = el(
        "li",
        { class: "robot", "data-robot-id": robot.id },
        el("header", {}, checkbox, el("span", { class: "swatch" }), el("span", { class: "name" }, robot.id),
          el("span", { class: "state" })),
        el("dl"),
      );
    }
    if (ul.children[index] !== item) ul.insertBefore(item, ul.children[index] ?? null);
    item.querySelector(".swatch").style.background = colourOf(robot.id);

    const status = statuses.get(robot.id);
    const age = status && status.last_message_age_s != null
      ? status.last_message_age_s + (nowMs - status.fetched_ms) / 1000
      : null;
    const isLive = live.has(robot.id) ? live.get(robot.id) : robot.messages > 0;
    const state = item.querySelector(".state");
    state.textContent = isLive ? "live" : "silent";
    state.className = `state ${isLive ? "live" : "silent"}`;

    const [x, y, theta] = robot.pose;
    const rows = [
      ["pose", `${x.toFixed(2)}, ${y.toFixed(2)} m, ${(theta * 180 / Math.PI).toFixed(0)}°`],
      ["last message", formatAge(age)],
      ["messages", String(robot.messages)],
    ];
    if (status) {
      rows.push(["rejected", String(status.rejected)]);
      rows.push(["stale", String(status.stale)]);
      rows.push(["bytes", formatBytes(status.bytes)]);
      rows.push(["landmarks", `${status.landmarks_contributed} of ${status.landmarks_total}`]);
      if (status.grid_tiles_total > 0) rows.push(["grid tiles", `${status.grid_tiles} of ${status.grid_tiles_total}`]);
      if ("aligned" in status) rows.push(["aligned", status.aligned ? "yes" : "no"]);
      if (status.last_rejection) rows.push(["last rejection", status.last_rejection]);
    }
    item.querySelector("dl").replaceChildren(definitions(rows));
  });
}

/** Fleet totals from the map, the robot statuses and `/api/v1/stats`. */
export function renderFleet(dl, map, statuses, live, stats) {
  const robots = map ? map.robots : [];
  const sum = (field) => robots.reduce((total, r) => total + (statuses.get(r.id)?.[field] ?? 0), 0);
  const liveCount = robots.filter((r) => live.get(r.id) ?? r.messages > 0).length;
  const rows = [
    ["robots", `${robots.length} (${liveCount} live)`],
    ["landmarks", String(map ? map.landmarks.length : 0)],
    ["messages", String(robots.reduce((total, r) => total + r.messages, 0))],
    ["rejected", String(sum("rejected"))],
    ["bytes", formatBytes(sum("bytes"))],
  ];
  if (stats) {
    rows.push(["received", String(stats.ingest.received)]);
    rows.push(["dropped at queue", String(stats.ingest.dropped)]);
    rows.push(["versions published", String(stats.ingest.published)]);
  }
  dl.replaceChildren(definitions(rows));
}
