// The skeleton drawing of gesture-jax's two pages, the viewer (viewer.html) and the live page
// (live.html); gesture_jax/viewer.py inlines it into both, so each page stays one
// self-contained file. A skeleton here is { parents, left, center, radius, floor }: parent index
// per node (-1 for a root), whether it is a left-side node (drawn lighter), and the view box
// (centre, half-extent, floor height, in the clip's units); a camera is { yaw, pitch, zoom }.
const BACKGROUND = "#ffffff";

// Perspective: orbit (yaw about the vertical, then pitch) around the skeleton's centre, camera
// on +z at 3.2 half-extents.
function projector(camera, skeleton, w, h) {
  const cy = Math.cos(camera.yaw), sy = Math.sin(camera.yaw);
  const cp = Math.cos(camera.pitch), sp = Math.sin(camera.pitch);
  const c = skeleton.center, distance = 3.2 * skeleton.radius;
  const focal = 0.4 * Math.min(w, h) * (distance / skeleton.radius) * camera.zoom;
  return (x, y, z) => {
    x -= c[0]; y -= c[1]; z -= c[2];
    const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;
    const y2 = cp * y - sp * z1, z2 = sp * y + cp * z1;
    const depth = Math.max(1e-3 * distance, distance - z2);
    return [w / 2 + focal * x1 / depth, h / 2 - focal * y2 / depth];
  };
}

function drawFloor(ctx, skeleton, project, scale) {
  const c = skeleton.center, r = skeleton.radius, n = 8;
  ctx.strokeStyle = "#e2e2e2";
  ctx.lineWidth = scale;
  ctx.beginPath();
  for (let k = 0; k <= n; k++) {
    const u = -r + (2 * r * k) / n;
    for (const [a, b] of [[[u, -r], [u, r]], [[-r, u], [r, u]]]) {
      const p = project(c[0] + a[0], skeleton.floor, c[2] + a[1]);
      const q = project(c[0] + b[0], skeleton.floor, c[2] + b[1]);
      ctx.moveTo(p[0], p[1]);
      ctx.lineTo(q[0], q[1]);
    }
  }
  ctx.stroke();
}

// One frame on ``canvas`` (resized to its CSS size × the pixel ratio): the floor grid and the
// bones of the pose at ``pos[base ...]`` (x, y, z per node), the left side lighter, drawn first.
function drawSkeleton(canvas, ctx, skeleton, camera, pos, base, color) {
  const scale = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(canvas.clientWidth * scale));
  const h = Math.max(1, Math.round(canvas.clientHeight * scale));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  ctx.fillStyle = BACKGROUND;
  ctx.fillRect(0, 0, w, h);
  const project = projector(camera, skeleton, w, h);
  drawFloor(ctx, skeleton, project, scale);
  const joints = skeleton.parents.length, screen = [];
  for (let j = 0; j < joints; j++) {
    const o = base + 3 * j;
    screen.push(project(pos[o], pos[o + 1], pos[o + 2]));
  }
  ctx.lineCap = "round";
  ctx.lineWidth = 3 * scale;
  for (const left of [true, false]) {
    ctx.strokeStyle = color;
    ctx.globalAlpha = left ? 0.45 : 1.0;
    ctx.beginPath();
    for (let j = 0; j < joints; j++) {
      const p = skeleton.parents[j];
      if (p < 0 || skeleton.left[j] !== left) continue;
      ctx.moveTo(screen[p][0], screen[p][1]);
      ctx.lineTo(screen[j][0], screen[j][1]);
    }
    ctx.stroke();
  }
  ctx.globalAlpha = 1.0;
}
