import numpy as np
from tests.test_deformable_rope import *  # noqa
def test_diag(trace):
    z = trace.obs.reshape(*trace.obs.shape[:2], -1, 3)[..., 2]
    zmin = z.min(axis=(1, 2))
    print('expert zmin', np.sort(zmin[:50])[:5], 'random zmin', np.sort(zmin[50:])[:5])
    print('count below 0: expert', (zmin[:50] < 0).sum(), 'random', (zmin[50:] < 0).sum())
    i = np.argmin(zmin); t = np.argmin(z[i].min(-1))
    print('worst ep', i, 'step', t, z[i, t].round(3), 'prog', trace.progress[i, t])
    print('speed max expert', trace.speed[:50].max(), 'random', trace.speed[50:].max())
    print('final success', trace.success[:50, -1].mean(), trace.success[50:, -1].mean())
