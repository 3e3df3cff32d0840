// The map view's camera: world metres (x right, y up) ↔ canvas CSS pixels (y down).

export class Camera {
  constructor() {
    /** World point at the centre of the canvas [m]. */
    this.cx = 0;
    this.cy = 0;
    /** Zoom [CSS px per m]. */
    this.scale = 20;
    /** Canvas size [CSS px]. */
    this.width = 1;
    this.height = 1;
  }

  resize(width, height) {
    this.width = Math.max(width, 1);
    this.height = Math.max(height, 1);
  }

  /** Canvas pixel of world point (x, y). */
  toScreen(x, y) {
    return [(x - this.cx) * this.scale + this.width / 2, this.height / 2 - (y - this.cy) * this.scale];
  }

  /** World point of canvas pixel (px, py). */
  toWorld(px, py) {
    return [(px - this.width / 2) / this.scale + this.cx, (this.height / 2 - py) / this.scale + this.cy];
  }

  /** Moves the view by a drag of (dx, dy) pixels: the world follows the pointer. */
  panBy(dx, dy) {
    this.cx -= dx / this.scale;
    this.cy += dy / this.scale;
  }

  /** Zooms by `factor` keeping the world point under pixel (px, py) in place. */
  zoomAt(px, py, factor) {
    const [wx, wy] = this.toWorld(px, py);
    this.scale = Math.min(Math.max(this.scale * factor, 0.05), 5000);
    const [nx, ny] = this.toWorld(px, py);
    this.cx += wx - nx;
    this.cy += wy - ny;
  }

  /** Shows the world box [x0, y0, x1, y1] with a margin of `marginPx`. */
  fit([x0, y0, x1, y1], marginPx = 30) {
    const w = Math.max(x1 - x0, 1);
    const h = Math.max(y1 - y0, 1);
    this.cx = (x0 + x1) / 2;
    this.cy = (y0 + y1) / 2;
    const sx = (this.width - 2 * marginPx) / w;
    const sy = (this.height - 2 * marginPx) / h;
    this.scale = Math.min(Math.max(Math.min(sx, sy), 0.05), 5000);
  }
}
