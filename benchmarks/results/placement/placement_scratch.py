"""Scratch: at each placement, how far the released cube lands from the cube below, split into the grasp
offset (cube vs tcp at release, true) and the reading error of the lower cube (pixels source).
usage: placement_scratch.py CKPT SOURCE SEED0 N [key=value overrides]"""
import sys, json, numpy as np, gymnasium as gym
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))  # the project root
import meco_envs  # noqa
from meco_policy.pipeline.modeling_policy import load_policy
from meco_policy.model.state_targets import WORKSPACE_CENTER_M, WORKSPACE_SCALE_M
from robots.arx_r5.kinematics import ArmKinematics

ckpt, source, seed0, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
over = {k: json.loads(v) for k, v in (a.split('=', 1) for a in sys.argv[5:])}
pol = load_policy(ckpt, object_source=source, **over)
S, C = np.asarray(WORKSPACE_SCALE_M), np.asarray(WORKSPACE_CENTER_M)
reads = []
if source == 'pixels':
    orig = pol.locate
    def spy(*a):
        out = orig(*a); reads.append(out.numpy().reshape(-1, 3, 5)[0, :, :3] * S + C); return out
    pol.locate = spy
fk = ArmKinematics().fk_tcp
env = gym.make('MecoStackCubesRandomized-v0', obs_type='all')
rows = []
for seed in range(seed0, seed0 + n):
    obs, info = env.reset(seed=seed); pol.reset(); reads.clear()
    u = env.unwrapped
    held_prev = np.zeros(3, bool); pending = []; k = 0
    for t in range(400):
        o = {key: obs[key] for key in ('pixels', 'camera', 'agent_pos', 'environment_state')}
        o['task'] = info['task']
        a = pol.select_action(o)
        cs = u.probe.cube_state(u.data)
        pos = cs.positions_m.copy()
        tcp = fk(np.asarray(obs['agent_pos'])[:6])[:3, 3]
        for i in np.where(held_prev & ~cs.held)[0]:
            below = [j for j in range(3) if j != i and pos[j, 2] < pos[i, 2] - 0.02]
            j = min(below, key=lambda j: np.linalg.norm(pos[j, :2] - pos[i, :2])) if below else None
            rerr = None if (j is None or not reads) else float(np.linalg.norm(reads[-1][j, :2] - pos[j, :2]) * 1000)
            pending.append(dict(seed=seed, t=t, i=int(i), j=None if j is None else int(j), k=k,
                                grasp_off=float(np.linalg.norm(pos[i, :2] - tcp[:2]) * 1000),
                                tcp_vs_target=None if j is None else float(np.linalg.norm(tcp[:2] - pos[j, :2]) * 1000),
                                read_err_target=rerr, settle_t=t + 15))
            k += 1
        for p in pending:
            if p['settle_t'] == t and p['j'] is not None:
                p['final_off'] = float(np.linalg.norm(pos[p['i'], :2] - pos[p['j'], :2]) * 1000)
        held_prev = cs.held.copy()
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            break
    for p in pending:
        p['success'] = bool(info.get('is_success')); p['progress'] = float(info.get('progress', 0))
        rows.append(p)
        print({k: (round(v, 1) if isinstance(v, float) else v) for k, v in p.items()}, flush=True)
    print('seed', seed, 'success', info.get('is_success'), 'progress', info.get('progress'), 'releases', k, 'end_t', t, 'held_end', cs.held.astype(int).tolist(), 'z_end', np.round(pos[:, 2]*1000).astype(int).tolist(), flush=True)
    rows.append(dict(seed=seed, summary=True, success=bool(info.get('is_success')), releases=k, end_t=t))
json.dump(rows, open(f'/tmp/place_{source}_{seed0}.json', 'w'))
