"""Contact sheets of a recorded episode so a person can see the scene: one row per camera, columns over time.

    python -m amc_jax.sim.preview DATASET_DIR [--episode E] [--frames 8] [--out sheet.png]

Reads through `amc_jax.lerobot.LeRobotDataset`, so it also shows what the training pipeline will decode.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image
from PIL import ImageDraw

from amc_jax.lerobot import LeRobotDataset


def contact_sheet(ds: LeRobotDataset, episode: int, *, n_frames: int = 8, scale: int = 2) -> Image.Image:
    """An RGB image: rows = cameras, columns = n_frames frames evenly spread over the episode, captioned."""
    a, b = ds.episode_bounds(episode)
    idx = np.unique(np.linspace(a, b - 1, num=min(n_frames, b - a)).round().astype(np.int64))
    cams = ds.camera_keys
    if not cams:
        raise ValueError(f"{ds.root} has no image or video features to preview")
    rows = [np.concatenate(list(ds.images(cam, idx)), axis=1) for cam in cams]
    grid = np.concatenate(rows, axis=0)
    img = Image.fromarray(grid).resize((grid.shape[1] * scale, grid.shape[0] * scale), Image.NEAREST)
    meta = ds.episode_meta(episode)
    header = 14 * 3
    sheet = Image.new("RGB", (img.width, img.height + header), (255, 255, 255))
    sheet.paste(img, (0, header))
    draw = ImageDraw.Draw(sheet)
    subtasks = []
    for i in idx:
        s = ds.frame(int(i), keys=["subtask"])["subtask"]
        if not subtasks or subtasks[-1] != s:
            subtasks.append(s)
    draw.text(
        (4, 1),
        f"episode {episode} ({meta.get('split')}, {meta.get('family', '?')}): {meta['tasks'][0]}",
        fill=(0, 0, 0),
    )
    draw.text((4, 15), "subtasks: " + " | ".join(subtasks)[:200], fill=(0, 0, 0))
    draw.text(
        (4, 29), "rows: " + ", ".join(c.rsplit(".", 1)[-1] for c in cams) + f"; frames {idx.tolist()}", fill=(0, 0, 0)
    )
    return sheet


def preview_dataset(root: str | Path, *, n_frames: int = 8, out_dir: str | Path | None = None) -> list[Path]:
    """One contact sheet per family (its first episode) under root/preview/; returns the PNG paths."""
    ds = LeRobotDataset(root)
    out_dir = Path(out_dir) if out_dir is not None else Path(root) / "preview"
    out_dir.mkdir(parents=True, exist_ok=True)
    seen: dict[str, int] = {}
    for ep in range(ds.num_episodes):
        fam = str(ds.episode_meta(ep).get("family", "episode"))
        seen.setdefault(fam, ep)
    paths = []
    for fam, ep in seen.items():
        path = out_dir / f"{fam}_episode{ep:04d}.png"
        contact_sheet(ds, ep, n_frames=n_frames).save(path)
        paths.append(path)
    ds.close()
    return paths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.sim.preview", description=__doc__.split("\n\n")[0])
    p.add_argument("root")
    p.add_argument("--episode", type=int, default=None, help="one episode (default: the first of each family)")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--out", default=None, help="PNG path (with --episode) or folder")
    args = p.parse_args(argv)
    if args.episode is None:
        for path in preview_dataset(args.root, n_frames=args.frames, out_dir=args.out):
            print(path)
        return 0
    ds = LeRobotDataset(args.root)
    out = Path(args.out) if args.out else Path(args.root) / "preview" / f"episode{args.episode:04d}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    contact_sheet(ds, args.episode, n_frames=args.frames).save(out)
    print(json.dumps({"episode": args.episode, "png": str(out)}))
    return 0


if __name__ == "__main__":
    from amc_jax import entry

    raise SystemExit(entry.run(main, prog="python -m amc_jax.sim.preview"))
