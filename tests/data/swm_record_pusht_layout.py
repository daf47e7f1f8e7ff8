"""Record swm/PushT-v1 with stable-worldmodel's own recorder; run by a python that has swm and pymunk >= 7.

python swm_record_pusht.py OUT.h5 EPISODES STEPS IMAGE
"""

import sys
import types

import torch

torch.set_num_threads(1)
try:
    import torchvision  # noqa: F401
except Exception:  # noqa: BLE001 - the CUDA wheel does not import with CPU torch; swm only needs the name
    for k in [k for k in sys.modules if k.startswith("torchvision")]:
        del sys.modules[k]
    tv, tvt = types.ModuleType("torchvision"), types.ModuleType("torchvision.tv_tensors")
    tvt.Image = lambda x, *a, **k: x
    tv.tv_tensors = tvt
    sys.modules.update({"torchvision": tv, "torchvision.tv_tensors": tvt})
import stable_worldmodel as swm  # noqa: E402

out, episodes, steps, image = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
world = swm.World("swm/PushT-v1", num_envs=1, image_shape=(image, image), max_episode_steps=steps)
world.set_policy(swm.policy.RandomPolicy(seed=0))
world.collect(out, episodes=episodes, seed=0, format="hdf5", progress=False)
