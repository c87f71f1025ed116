"""Render ``tasks.png``: one frame of each task family, as the sim node publishes on sim/image.

Each frame is env 0 of a :class:`safe_sim_bridge.vector.VectorEnv` with ``render_size``
(exactly what ``sim_node`` draws with ``image_period`` > 0), after a few steps of random
actions from the epoch-0 reset. Usage: ``python docs/images/render_tasks.py`` (writes next to
this file).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from safe_sim_bridge.vector import VectorEnv

TASKS = (
    "SafetyHalfCheetahVelocity-v1",
    "SafetyPointGoal1-v0",
    "SafetyCarGoal1-v0",
    "SafetyPointCircle1-v0",
)
WIDTH, HEIGHT, STEPS = 320, 240, 40


def frame(task: str) -> np.ndarray:
    env = VectorEnv(task, 1, seed=0, render_size=(WIDTH, HEIGHT))
    try:
        env.reset_epoch(0)
        rng = np.random.default_rng(0)
        for _ in range(STEPS):
            env.step(rng.uniform(-1, 1, (1, env.act_dim)))
        return env.render_first()
    finally:
        env.close()


def main() -> None:
    strip = Image.new("RGB", (WIDTH * len(TASKS), HEIGHT))
    draw = ImageDraw.Draw(strip)
    for i, task in enumerate(TASKS):
        strip.paste(Image.fromarray(frame(task)), (i * WIDTH, 0))
        box = draw.textbbox((i * WIDTH + 6, 4), task)
        draw.rectangle((box[0] - 3, box[1] - 2, box[2] + 3, box[3] + 2), fill=(0, 0, 0))
        draw.text((i * WIDTH + 6, 4), task, fill=(255, 255, 255))
    out = Path(__file__).with_name("tasks.png")
    strip.save(out, optimize=True)
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
