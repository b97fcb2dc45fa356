"""Meta-World with the benchmark's scripted experts as demonstrations; any head (--head, default flow_inn).

    accelerate launch recipes/metaworld_flow_inn.py  # reach, push, button-press-topdown, drawer-close; tiny Qwen3-VL
    accelerate launch recipes/metaworld_flow_inn.py --head pi --max-steps 100
    accelerate launch recipes/metaworld_flow_inn.py data.suite=metaworld:reach-v3 data.episodes_per_task=10

Presets, flags and key=value overrides: vla_adapter/recipes.py.
"""

import sys

from vla_adapter.recipes import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    if not any(a == "--preset" or a.startswith("--preset=") for a in argv):
        argv = ["--preset", "metaworld", *argv]
    sys.exit(main(head="flow_inn", argv=argv, description=__doc__.splitlines()[0]))
