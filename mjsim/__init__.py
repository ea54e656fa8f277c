"""mjsim: four UAVs carrying a semi-flexible payload, on MuJoCo, under the CLF-CBF QP.

Importing the package selects MuJoCo's headless EGL backend unless the user
has chosen one (``MUJOCO_GL``); it must happen before mujoco is imported.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
