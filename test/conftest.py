"""Make the three packages importable from a source checkout (CI also builds them with colcon)."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for pkg in ("tvc_plant_sim", "tvc_controller", "tvc_estimator"):
    path = os.path.join(ROOT, "src", pkg)
    if path not in sys.path:
        sys.path.insert(0, path)
