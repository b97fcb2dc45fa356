"""Qwen3-VL backbone (last three layers) + the Pi-style action expert (10 steps) on LIBERO.

    accelerate launch recipes/libero_pi.py                        # embedded default: tiny offline Qwen3-VL,
                                                                   # scripted libero_object demos (generated once)
    accelerate launch recipes/libero_pi.py --max-steps 50 --output-dir outputs/try train.batch_size=4
    accelerate launch recipes/libero_pi.py --preset qwen3vl-4b    # Qwen3-VL-4B, a published LeRobot LIBERO set
    accelerate launch recipes/libero_pi.py --resume               # continue the latest checkpoint

Presets, flags and key=value overrides: vla_adapter/recipes.py.
"""

import sys

from vla_adapter.recipes import main

if __name__ == "__main__":
    sys.exit(main(head="pi", description=__doc__.splitlines()[0]))
