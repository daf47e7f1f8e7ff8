"""Record swm/PushT-v1 with stable-worldmodel's own recorder; run by a python that has swm and pymunk>=7.

    python swm_record_pusht.py OUT.h5 EPISODES STEPS IMAGE TARGETS.npy

swm's PushT needs pymunk >= 7 and gym-pusht (jlaw's PushT) needs pymunk < 7, so this runs in a second venv
(.ci/run makes it; tests/data/test_swm_interop.py finds it through JLAW_SWM_RECORDER_PYTHON). Besides the
recording it saves, for every environment step, the action it was given and the absolute target swm's PD
controller was driven towards (read from the environment itself), so that the test can check which row's agent
xy converts which action exactly.
"""

import sys
import types

import numpy as np
import torch

torch.set_num_threads(1)
try:
    import torchvision  # noqa: F401
except Exception:  # the CUDA wheel does not import with CPU torch; swm only needs the name at import
    for k in [k for k in sys.modules if k.startswith("torchvision")]:
        del sys.modules[k]
    tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.tv_tensors")
    tvt.Image = lambda x, *a, **k: x
    tv.tv_tensors = tvt
    sys.modules.update({"torchvision": tv, "torchvision.tv_tensors": tvt})
import stable_worldmodel as swm  # noqa: E402
from stable_worldmodel.envs.pusht.env import PushT  # noqa: E402

out, episodes, steps, image, targets_out = (
    sys.argv[1],
    int(sys.argv[2]),
    int(sys.argv[3]),
    int(sys.argv[4]),
    sys.argv[5],
)
log = []
step = PushT.step


def logged_step(self, action):
    a = np.asarray(action, dtype=np.float64).copy()
    agent = np.array(self.agent.position, dtype=np.float64)
    log.append(np.r_[a, agent + a * self.action_scale if self.relative else a])
    return step(self, action)


PushT.step = logged_step
world = swm.World("swm/PushT-v1", num_envs=1, image_shape=(image, image), max_episode_steps=steps)
world.set_policy(swm.policy.RandomPolicy(seed=0))
world.collect(out, episodes=episodes, seed=0, format="hdf5", progress=False)
np.save(targets_out, np.array(log))
