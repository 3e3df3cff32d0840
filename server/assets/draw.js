// Draws one frame of the map: grid, landmarks with 95 % ellipses, trajectories, robots.

import { covarianceEllipse } from "./geometry.js";

/** Colour of global (fused) landmarks. */
export const GLOBAL_LANDMARK_COLOUR = "#3b3f4a";

/** Distinguishable robot colours, assigned in the order robots are first seen. */
export const ROBOT_PALETTE = [
  "#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#9a6324",
];

/** The robot a landmark id belongs to ("r2/5" → "r2"), or null for a global landmark. */
export function landmarkOwner(id) {
  const slash = id.indexOf("/");
  return slash < 0 ? null : id.slice(0, slash);
}

/**
 * Draws `scene` ({grid, landmarks, robots, trajectories}) through `camera` on the 2-D
 * context `ctx` (already scaled to CSS pixels). `layers`: {grid, landmarks, trajectories}
 * booleans and `hidden`, the set of robot ids not to draw. Returns what was drawn.
 */
export function drawScene(ctx, camera, scene, layers, colourOf) {
  const drawn = { grid: false, landmarks: 0, robots: 0 };
  ctx.fillStyle = "#e9ebef";
  ctx.fillRect(0, 0, camera.width, camera.height);

  if (layers.grid && scene.grid) {
    const { bitmap, bounds } = scene.grid;
    const [left, top] = camera.toScreen(bounds.x0, bounds.y1);
    const [right, bottom] = camera.toScreen(bounds.x1, bounds.y0);
    ctx.imageSmoothingEnabled = (right - left) < bitmap.width; // sharp cells when zoomed in
    ctx.drawImage(bitmap, left, top, right - left, bottom - top);
    drawn.grid = true;
  }

  drawGridLines(ctx, camera);

  if (layers.landmarks) {
    for (const landmark of scene.landmarks) {
      const owner = landmarkOwner(landmark.id);
      if (owner !== null && layers.hidden.has(owner)) continue;
      drawLandmark(ctx, camera, landmark, owner === null ? GLOBAL_LANDMARK_COLOUR : colourOf(owner));
      drawn.landmarks += 1;
    }
  }

  if (layers.trajectories) {
    for (const [id, points] of scene.trajectories) {
      if (layers.hidden.has(id) || points.length < 2) continue;
      ctx.strokeStyle = colourOf(id);
      ctx.globalAlpha = 0.7;
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      points.forEach(([x, y], i) => {
        const [px, py] = camera.toScreen(x, y);
        if (i === 0) ctx.moveTo(px, py); else ctx.lineTo(px, py);
      });
      ctx.stroke();
      ctx.globalAlpha = 1;
    }
  }

  for (const robot of scene.robots) {
    if (layers.hidden.has(robot.id)) continue;
    drawRobot(ctx, camera, robot, colourOf(robot.id));
    drawn.robots += 1;
  }
  return drawn;
}

/** Faint metre lines (every 1, 10 or 100 m, whichever is ≥ 40 px apart). */
function drawGridLines(ctx, camera) {
  let step = 1;
  while (step * camera.scale < 40) step *= 10;
  const [x0, y1] = camera.toWorld(0, 0);
  const [x1, y0] = camera.toWorld(camera.width, camera.height);
  ctx.strokeStyle = "rgba(0, 0, 0, 0.07)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
    const [px] = camera.toScreen(x, 0);
    ctx.moveTo(Math.round(px) + 0.5, 0);
    ctx.lineTo(Math.round(px) + 0.5, camera.height);
  }
  for (let y = Math.ceil(y0 / step) * step; y <= y1; y += step) {
    const [, py] = camera.toScreen(0, y);
    ctx.moveTo(0, Math.round(py) + 0.5);
    ctx.lineTo(camera.width, Math.round(py) + 0.5);
  }
  ctx.stroke();
}

function drawLandmark(ctx, camera, landmark, colour) {
  const [px, py] = camera.toScreen(landmark.x, landmark.y);
  const { major_m, minor_m, angle_rad } = covarianceEllipse(landmark.cov);
  ctx.strokeStyle = colour;
  ctx.fillStyle = colour;
  ctx.lineWidth = 1;
  const rx = major_m * camera.scale;
  const ry = minor_m * camera.scale;
  if (Number.isFinite(rx) && Number.isFinite(ry) && rx >= 1) {
    ctx.globalAlpha = 0.6;
    ctx.beginPath();
    // Screen y points down: a world angle θ is −θ on the canvas.
    ctx.ellipse(px, py, rx, Math.max(ry, 0.5), -angle_rad, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.globalAlpha = 1;
  }
  ctx.fillRect(px - 1.5, py - 1.5, 3, 3);
}

function drawRobot(ctx, camera, robot, colour) {
  const [x, y, theta] = robot.pose;
  const [px, py] = camera.toScreen(x, y);
  const size = 11; // px, whatever the zoom
  const c = Math.cos(-theta);
  const s = Math.sin(-theta);
  const corner = (fx, fy) => [px + size * (fx * c - fy * s), py + size * (fx * s + fy * c)];
  ctx.fillStyle = colour;
  ctx.strokeStyle = "#ffffff";
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.moveTo(...corner(1.3, 0));
  ctx.lineTo(...corner(-0.8, 0.75));
  ctx.lineTo(...corner(-0.4, 0));
  ctx.lineTo(...corner(-0.8, -0.75));
  ctx.closePath();
  ctx.fill();
  ctx.stroke();
  ctx.fillStyle = "#1d2330";
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillText(robot.id, px + size + 2, py - size);
}
