"""A self-contained 3D view of Gaussians for an HTML page that opens from the file, offline.

The page gets the Gaussians' centres (quantised to 16 bits in their bounding box), a radius and a
class index each, the palette and the dataset's cameras, all inline; a few hundred lines of plain
JavaScript splat them into a canvas with a software z-buffer (each Gaussian a disc of its 3-sigma
screen radius, nearest wins), so nothing needs WebGL, a GPU, a server or a network. Drag to look
around, the wheel or W/S to move, A/D to strafe, Q/E down/up; the camera list jumps to a dataset
view; clicking a class in the legend hides or shows it (hide the ceiling to look in from above).
"""

from __future__ import annotations

import base64
import html
import json
from typing import Sequence

import numpy as np

MAX_SPLATS = 60000


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def scene_payload(means: np.ndarray,  # [N, 3]
                  radii: np.ndarray,  # [N] world units
                  labels: np.ndarray,  # [N] class index, -1 none
                  class_names: Sequence[str], colours: np.ndarray,  # [C, 3] u8
                  c2w: np.ndarray,  # [V, 4, 4] OpenCV camera-to-world
                  fov_y: float, aspect: float, camera_names: Sequence[str], seed: int = 0) -> dict:
    """The JSON the page's script reads (at most MAX_SPLATS Gaussians, a seeded subset beyond)."""
    means = np.asarray(means, np.float64)
    keep = np.arange(len(means))
    if len(keep) > MAX_SPLATS:
        keep = np.sort(np.random.default_rng(seed).choice(len(keep), MAX_SPLATS, replace=False))
    m = means[keep]
    lo, hi = m.min(0), m.max(0)
    q = np.round((m - lo) / np.maximum(hi - lo, 1e-9) * 65535).astype("<u2")
    r = np.asarray(radii, np.float64)[keep]
    r_max = float(max(np.percentile(r, 99.5), 1e-9))
    rq = np.clip(np.round(r / r_max * 255), 1, 255).astype(np.uint8)
    lab = np.asarray(labels, np.int64)[keep]
    lab = np.where((lab >= 0) & (lab < len(class_names)), lab, 255).astype(np.uint8)
    up = -np.asarray(c2w)[:, :3, 1].mean(0)
    cams = [{"name": str(n), "eye": c[:3, 3].tolist(), "R": c[:3, :3].tolist()} for n, c in zip(camera_names, np.asarray(c2w))]
    return {"n": int(len(keep)), "lo": lo.tolist(), "hi": hi.tolist(), "pos": _b64(q), "rad": _b64(rq),
            "rmax": r_max, "lab": _b64(lab), "names": [str(c) for c in class_names],
            "colours": np.asarray(colours, int)[:, :3].tolist(), "cams": cams, "fov": float(fov_y),
            "aspect": float(aspect), "up": (up / max(np.linalg.norm(up), 1e-9)).tolist()}


def scene_html(payload: dict, element_id: str = "scene3d", width: int = 800) -> str:
    """A <div> with the canvas, the controls, the legend and the script (no external resource)."""
    height = int(round(width / max(payload["aspect"], 1e-3)))
    data = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
    eid = html.escape(element_id)
    return (f'<div id="{eid}" class="scene3d" data-status="loading">'
            f'<canvas width="{width}" height="{height}" tabindex="0" '
            f'style="background:#111;cursor:grab;max-width:100%"></canvas>'
            f'<div class="controls"><label>camera <select></select></label> '
            f'<span class="info"></span></div><div class="legend3d"></div>'
            f'<script type="application/json">{data}</script>'
            f"<script>{_SCRIPT.replace('__ID__', json.dumps(element_id))}</script></div>")


_SCRIPT = r"""
(function () {
  const root = document.getElementById(__ID__);
  try {
    const d = JSON.parse(root.querySelector('script[type="application/json"]').textContent);
    const bytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0));
    const q = new Uint16Array(bytes(d.pos).buffer), rq = bytes(d.rad), lab = bytes(d.lab);
    const n = d.n, P = new Float32Array(3 * n), R = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      for (let k = 0; k < 3; k++) P[3 * i + k] = d.lo[k] + (q[3 * i + k] / 65535) * (d.hi[k] - d.lo[k]);
      R[i] = (rq[i] / 255) * d.rmax;
    }
    const canvas = root.querySelector("canvas"), ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, f = H / (2 * Math.tan(d.fov / 2));
    const img = ctx.createImageData(W, H), px = new Uint32Array(img.data.buffer), zb = new Float32Array(W * H);
    const pal = new Uint32Array(256).fill(0xff404040);
    d.colours.forEach((c, i) => { pal[i] = (255 << 24) | (c[2] << 16) | (c[1] << 8) | c[0]; });
    const hidden = new Uint8Array(256);
    // camera: eye + rotation (rows: right, down, forward in world), OpenCV axes like the dataset
    let eye = d.cams[0].eye.slice(), Rw = d.cams[0].R.map((r) => r.slice());
    const col = (M, j) => [M[0][j], M[1][j], M[2][j]];
    const norm = (v) => { const l = Math.hypot(v[0], v[1], v[2]) || 1; return v.map((x) => x / l); };
    const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let fwd = col(Rw, 2);
    function basis() {
      const right = norm(cross(fwd, d.up)), down = cross(fwd, right);
      return [right, down, fwd];
    }
    function draw() {
      const [rt, dn, fw] = basis();
      px.fill(0xff111111); zb.fill(Infinity);
      let drawn = 0;
      for (let i = 0; i < n; i++) {
        if (hidden[lab[i]]) continue;
        const x = P[3 * i] - eye[0], y = P[3 * i + 1] - eye[1], z = P[3 * i + 2] - eye[2];
        const zc = x * fw[0] + y * fw[1] + z * fw[2];
        if (zc < 0.05) continue;
        const u = f * (x * rt[0] + y * rt[1] + z * rt[2]) / zc + W / 2;
        const v = f * (x * dn[0] + y * dn[1] + z * dn[2]) / zc + H / 2;
        const r = Math.min(Math.max(f * R[i] / zc, 0.7), 24);
        const u0 = Math.max(0, Math.floor(u - r)), u1 = Math.min(W - 1, Math.ceil(u + r));
        const v0 = Math.max(0, Math.floor(v - r)), v1 = Math.min(H - 1, Math.ceil(v + r));
        if (u0 > u1 || v0 > v1) continue;
        drawn++;
        const c = pal[lab[i]], r2 = r * r;
        for (let yy = v0; yy <= v1; yy++) {
          const dy = yy + 0.5 - v;
          for (let xx = u0; xx <= u1; xx++) {
            const dx = xx + 0.5 - u;
            if (dx * dx + dy * dy > r2 && r > 1) continue;
            const o = yy * W + xx;
            if (zc < zb[o]) { zb[o] = zc; px[o] = c; }
          }
        }
      }
      ctx.putImageData(img, 0, 0);
      root.dataset.status = "drawn " + drawn + " of " + n + " splats";
      root.querySelector(".info").textContent = drawn + " of " + n + " Gaussians in view \u00b7 drag: look, wheel/W/S: move, A/D: strafe, Q/E: down/up";
    }
    let pending = false;
    const redraw = () => { if (!pending) { pending = true; requestAnimationFrame(() => { pending = false; draw(); }); } };
    function turn(dx, dy) {
      const [rt, dn, fw] = basis();
      const a = -dx * 0.005, b = dy * 0.005;
      let nf = fw.map((x, k) => x * Math.cos(a) + rt[k] * Math.sin(a));
      nf = nf.map((x, k) => x * Math.cos(b) + dn[k] * Math.sin(b) * -1);
      const upDot = nf[0] * d.up[0] + nf[1] * d.up[1] + nf[2] * d.up[2];
      if (Math.abs(upDot) < 0.98) fwd = norm(nf);
      redraw();
    }
    function move(along, amount) { eye = eye.map((x, k) => x + along[k] * amount); redraw(); }
    const step = Math.hypot(d.hi[0] - d.lo[0], d.hi[1] - d.lo[1], d.hi[2] - d.lo[2]) / 60;
    let drag = null;
    canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; canvas.style.cursor = "grabbing"; });
    window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      turn(e.clientX - drag[0], e.clientY - drag[1]); drag = [e.clientX, e.clientY];
    });
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); move(basis()[2], -Math.sign(e.deltaY) * step); }, { passive: false });
    canvas.addEventListener("keydown", (e) => {
      const [rt, dn, fw] = basis(), k = e.key.toLowerCase();
      const m = { w: [fw, step], s: [fw, -step], d: [rt, step], a: [rt, -step], q: [dn, step], e: [dn, -step] }[k];
      if (m) { e.preventDefault(); move(m[0], m[1]); }
    });
    const sel = root.querySelector("select");
    d.cams.forEach((c, i) => { const o = document.createElement("option"); o.value = i; o.textContent = c.name; sel.appendChild(o); });
    sel.addEventListener("change", () => { const c = d.cams[+sel.value]; eye = c.eye.slice(); fwd = col(c.R, 2); redraw(); });
    const legend = root.querySelector(".legend3d");
    d.names.forEach((name, i) => {
      const s = document.createElement("span");
      s.className = "swatch3d"; s.style.cssText = "display:inline-block;margin:2px 8px 2px 0;cursor:pointer";
      const c = d.colours[i];
      s.innerHTML = '<i style="display:inline-block;width:12px;height:12px;margin-right:4px;background:rgb(' + c.join(",") + ')"></i>';
      s.appendChild(document.createTextNode(name));
      s.title = "click to hide / show";
      s.addEventListener("click", () => { hidden[i] ^= 1; s.style.opacity = hidden[i] ? 0.35 : 1; redraw(); });
      legend.appendChild(s);
    });
    draw();
  } catch (err) {
    root.dataset.status = "error: " + err;
    throw err;
  }
})();
"""
