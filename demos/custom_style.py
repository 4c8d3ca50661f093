"""A style of your own: define it in TOML, record its drivers, learn them, drive them.

    python demos/custom_style.py --out timid                   # about a minute
    python demos/custom_style.py --out tiny --tiny             # seconds
"""

import argparse
from pathlib import Path

from driverstyle.drive import drive
from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig, save
from driverstyle.learn.train import train
from driverstyle.metrics import format_stats, group_stats

STYLE = """
[styles.timid]
accel = 1.0          # IDM a, m/s²
decel = 1.5          # IDM b, comfortable deceleration, m/s²
tau = 2.5            # IDM T, desired time headway, s
min_gap = 4.0        # IDM s0, m
desired_speed = 24.0 # IDM v0, m/s
delta = 4.0          # IDM exponent
jitter = 0.1         # relative spread between drivers of this style
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tiny", action="store_true", help="tiny sizes, for a smoke test")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    drivers, episodes, duration, epochs = (2, 1, 6.0, 3) if args.tiny else (3, 4, 20.0, 40)

    style_file = args.out / "styles.toml"
    style_file.write_text(STYLE)
    # The timid drivers next to the built-in aggressive ones, so the embedding has a contrast.
    demos = generate(styles=["timid", "aggressive"], style_file=style_file, drivers_per_style=drivers,
                     episodes=episodes, duration=duration, seed=0, progress=False).table
    print(format_stats(group_stats(demos, by="style"), "style"))
    model = train(demos, config=TrainConfig(epochs=epochs, seed=0), progress=False)
    save(model, args.out / "model.pt")
    rollouts = drive(model, style="timid", episodes=2, duration=duration, seed=7, progress=False)
    print("\nthe learned timid drivers in SUMO:")
    print(format_stats(group_stats(rollouts.table, by="driver"), "driver"))


if __name__ == "__main__":
    main()
