"""Draw what the `/avatar/<i>/skeleton` channel shows, for docs/images/foxglove-skeleton.png.

The frame of the bundled capture with the most Lost segments is encoded by the Foxglove
encoder, decoded with google.protobuf from the SDK's published schema (as a viewer decodes it),
and the decoded spheres and lines are drawn in Foxglove's Z-up world: a picture of the
channel's content, made without Foxglove (this machine has no display). Needs the foxglove and
plot extras and protobuf (all in the test extra).

    python3 tools/render_foxglove_scene.py [--out docs/images/foxglove-skeleton.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import mocapstream
from mocapstream.scene.foxglove import SCENE_SCHEMA, SceneEncoder, log_times_ns
from mocapstream.scene.schemas import schema_data

REPO = Path(__file__).resolve().parents[1]


def scene_class():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema_data(SCENE_SCHEMA)).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(SCENE_SCHEMA))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", default=str(REPO / "fixtures" / "walk-240hz-lost.csv.gz"))
    ap.add_argument("--out", default=str(REPO / "docs" / "images" / "foxglove-skeleton.png"))
    args = ap.parse_args()

    with mocapstream.open_capture(args.capture) as cap:
        frames = np.concatenate(list(cap.frames()))
        rate = cap.rate_hz
    i = int(np.argmax((frames["lost"] == 1).sum(axis=1)))
    one = frames[i : i + 1]
    data = SceneEncoder().encode_frames(one, log_times_ns(one, rate)).skeleton[0]
    (entity,) = scene_class().FromString(data).entities

    from matplotlib.figure import Figure

    def z_up(p):  # noitom_world (Y up) as Foxglove's world shows it: (x, y, z) -> (x, -z, y)
        return p.x, -p.z, p.y

    fig = Figure(figsize=(5.0, 5.4), dpi=90)
    ax = fig.add_subplot(projection="3d")
    line = entity.lines[0]
    for a, b, c in zip(line.points[0::2], line.points[1::2], line.colors[0::2], strict=True):
        xs, ys, zs = zip(z_up(a), z_up(b), strict=True)
        ax.plot(xs, ys, zs, color=(c.r, c.g, c.b), linewidth=2.5)
    pts = np.array([z_up(s.pose.position) for s in entity.spheres])
    cols = [(s.color.r, s.color.g, s.color.b) for s in entity.spheres]
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=cols, s=18, depthshade=False)
    centre = pts.mean(axis=0)
    half = 0.5 * float(np.ptp(pts, axis=0).max())
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=10, azim=-35)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z up (m)")
    lost = [mocapstream.skeleton.AXIS_STUDIO.names[k]
            for k in np.flatnonzero(one["lost"][0] == 1)]
    fig.suptitle(f"/avatar/0/skeleton, frame {int(one['frame'][0])}: blue measured, red Lost = 1\n"
                 f"({', '.join(lost)})", fontsize=8)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}: frame {int(one['frame'][0])}, {len(lost)} Lost segments")


if __name__ == "__main__":
    main()
