#!/usr/bin/env python3
"""Model interop check between macacc and the reference PyTorch MACACC code.

README
------
This script is a manual check, not part of `cargo test` or CI. It needs
Python 3.11+ with torch (CPU is enough), numpy, pandas and safetensors, the
macacc binary, and an extracted copy of the reference repository
(DongChen06/MACACC), for example:

    python3 -m venv /tmp/torchvenv
    /tmp/torchvenv/bin/pip install torch numpy pandas safetensors
    mkdir -p /tmp/refsrc && git -C /path/to/MACACC archive HEAD | tar -x -C /tmp/refsrc
    cargo build --release
    ./target/release/macacc train --algorithm macacc --vehicles 3 --steps 3000 --output /tmp/interop/macacc3
    ./target/release/macacc train --algorithm ia2c   --vehicles 3 --steps 3000 --output /tmp/interop/ia2c3
    /tmp/torchvenv/bin/python scripts/interop/check_reference.py \
        --ref-src /tmp/refsrc --macacc ./target/release/macacc \
        --run /tmp/interop/macacc3 --run /tmp/interop/ia2c3 --work /tmp/interop/check

For every run directory (algorithm `macacc` or `ia2c`) it checks both
directions:

1. macacc -> reference: the run's model.safetensors is loaded into the
   reference policy (`QConseNet` for macacc, i.e. `agent = ia2c_qconsenet`
   with `QConseNetPolicy` per agent; `IA2C` with `LstmPolicy` for ia2c) with
   `load_state_dict(strict=True)`. The reference `CACCEnv` is run greedily
   (as trainer.py `perform`: argmax of the actor's probabilities, LSTM state
   reset at episode start) from the same initial factor, and its actions,
   headways and speeds are compared step by step with the CSV of
   `macacc simulate --policy RUN --init-factor F`.
2. reference -> macacc: a reference policy is freshly initialised with the
   reference initialisers and every tensor perturbed by N(0, p^2) noise
   (`--perturb`, default p = 0, 0.1, 0.3; p > 0 makes the biases non-zero),
   and with `--train-reference STEPS` also trained by the reference Trainer
   and saved by the reference's own `model.save` (checkpoint-N.pt). The
   tensors are saved with `safetensors.torch.save_file` under the reference
   `state_dict` keys and *no metadata*, next to a copy of the run's
   config.toml in a new run directory. `macacc simulate --policy` must accept
   it and choose the same greedy actions as the reference, and
   `macacc evaluate` must accept it and report, per episode, the same mean
   test-mode reward as the reference env run from the same initial factor
   (a mismatching episode is replayed with `simulate` to find where the
   actions part).

At a first divergence the script prints every agent's reference float32
probabilities and, for the agents that differ, the float64 probabilities
recomputed with numpy from the same tensors and inputs. A divergence whose
probability gap is within 4 float32 ulps of 0.25 is reported as a float
rounding near-tie (macacc's f32 exp/sigmoid/tanh are ~1e-7 approximations,
src/nn/kernels.rs) and does not fail the check unless `--strict`.

Exit status 0 when every comparison agrees, 1 otherwise. The environment
settings of the run's config.toml are written over the reference ini
(config/config_{qconsenet,ia2c}_{catchup,slowdown}.ini); the initial factor
replaces the reference's seeded draw after `CACCEnv.reset`.
"""

import argparse
import configparser
import json
import os
import shutil
import subprocess
import sys
import tomllib

import numpy as np

# Map macacc algorithm names to the reference `agent` setting, its config
# file stem and the reference model class name (see main.py init_agent).
REFERENCE = {
    'macacc': ('ia2c_qconsenet', 'qconsenet', 'QConseNet'),
    'ia2c': ('ia2c', 'ia2c', 'IA2C'),
}


STATS = {'episodes': 0, 'steps': 0, 'diverged': 0, 'near_tie': 0}
# A first divergence counts as a float rounding near-tie (and does not fail
# the check unless --strict) when, for every agent that differs, the
# reference's float32 probabilities of the two chosen actions are within
# NEAR_TIE (4 float32 ulps at 0.25).
NEAR_TIE = 4 * 2.0 ** -25
STRICT = False


def log(*a):
    print(*a, flush=True)


class Reference:
    """The reference modules, imported from an extracted source tree."""

    def __init__(self, src):
        sys.path.insert(0, os.path.abspath(src))
        import torch
        from agents import models
        from envs import cacc_env
        self.src = src
        self.torch = torch
        self.models = models
        self.cacc_env = cacc_env

    def config(self, run_cfg):
        """The reference ini for the run's algorithm and scenario, with the
        run's environment settings written over it."""
        alg = run_cfg['train']['algorithm']
        env = run_cfg['env']
        agent, stem, _ = REFERENCE[alg]
        path = os.path.join(self.src, 'config', f'config_{stem}_{env["scenario"]}.ini')
        ini = configparser.ConfigParser()
        ini.read(path)
        e = ini['ENV_CONFIG']
        assert e['agent'] == agent, (path, e['agent'])
        e['n_vehicle'] = str(env['vehicles'])
        e['scenario'] = 'cacc_' + env['scenario']
        e['control_interval_sec'] = repr(env['dt'])
        e['episode_length_sec'] = str(round(env['episode_steps'] * env['dt']))
        e['batch_size'] = str(env['n_step'])
        for key, ours in [('headway_min', 'h_min'), ('headway_st', 'h_st'),
                          ('headway_go', 'h_go'), ('speed_max', 'v_max'),
                          ('accel_min', 'u_min'), ('accel_max', 'u_max'),
                          ('headway_target', 'h_star'), ('speed_target', 'v_star'),
                          ('reward_v', 'w_v'), ('reward_u', 'w_u'),
                          ('collision_penalty', 'collision_penalty')]:
            e[key] = repr(float(env[ours]))
        # Hard-coded in the reference env; refuse runs that change them.
        assert env['w_c'] == self.cacc_env.COLLISION_WT, 'w_c differs from the reference'
        assert env['h_c'] == self.cacc_env.COLLISION_HEADWAY, 'h_c differs from the reference'
        m = ini['MODEL_CONFIG']
        m['num_fc'] = str(run_cfg['train']['n_fc'])
        m['num_lstm'] = str(run_cfg['train']['n_lstm'])
        m['batch_size'] = str(env['n_step'])
        # The reference computes T = int(episode_length_sec / dt).
        T = int(e.getint('episode_length_sec') / e.getfloat('control_interval_sec'))
        assert T == env['episode_steps'], 'episode length does not map to the reference'
        return ini

    def build(self, ini, alg, total_step=0):
        env = self.cacc_env.CACCEnv(ini['ENV_CONFIG'])
        cls = getattr(self.models, REFERENCE[alg][2])
        # total_step = 0: no optimiser or buffers, as in main.py evaluate_fn.
        model = cls(env.n_s_ls, env.n_a_ls, env.neighbor_mask, env.distance_mask,
                    env.coop_gamma, total_step, ini['MODEL_CONFIG'])
        if not total_step:
            model.policy.eval()
        return env, model

    def train(self, env, model, steps, out_dir):
        """Train with the reference Trainer (as main.py train, without
        tensorboard) and save with the reference model.save."""
        import trainer

        class NoWriter:
            def add_scalar(self, *a, **k):
                pass

            def flush(self):
                pass

        counter = trainer.Counter(steps, 2 * steps, steps)
        trainer.Trainer(env, model, counter, NoWriter(), output_path=out_dir).run()
        model.save(out_dir, counter.cur_step)
        return os.path.join(out_dir, f'checkpoint-{counter.cur_step}.pt')

    def reset_env(self, env, factor, train_mode):
        """Reset the reference env and put it at our initial factor."""
        env.train_mode = train_mode
        env.reset(test_ind=-1)
        if env.name.startswith('catchup'):
            env.hs[0][0] = env.h_star * factor  # hs_cur aliases hs[0]
        else:
            env.vs[0][:] = env.v_star * factor  # vs_cur aliases vs[0]
            decel = np.linspace(env.vs[0][0], env.v_star, 300)
            env.v0s = np.ones(env.T + 1) * env.v_star
            env.v0s[:len(decel)] = decel
        return env._get_state()

    def greedy_episode(self, env, model, factor, train_mode, max_steps=None):
        """trainer.py `perform`, recording actions, probabilities and states."""
        ob = self.reset_env(env, factor, train_mode)
        model.reset()
        done = True  # pre-decision done resets the LSTM states
        out = {'a': [], 'p': [], 'h': [np.array(env.hs_cur)], 'v': [np.array(env.vs_cur)],
               'r': [], 'ob': [ob]}
        while True:
            with self.torch.no_grad():
                probs = model.forward(ob, done)
            action = np.array([int(np.argmax(p)) for p in probs])
            ob, _, done, global_reward = env.step(action)
            out['a'].append(action)
            out['p'].append(np.array(probs))
            out['h'].append(np.array(env.hs_cur))
            out['v'].append(np.array(env.vs_cur))
            out['r'].append(global_reward)
            out['ob'].append(ob)
            if done or (max_steps and len(out['a']) >= max_steps):
                break
        return out


def read_csv(path, n):
    import pandas as pd
    df = pd.read_csv(path)
    return {
        'a': df[[f'a_{i}' for i in range(1, n + 1)]].iloc[1:].to_numpy().astype(int),
        'h': df[[f'h_{i}' for i in range(1, n + 1)]].to_numpy(),
        'v': df[[f'v_{i}' for i in range(1, n + 1)]].to_numpy(),
        'o': df[[f'o_{i}_{k}' for i in range(1, n + 1) for k in range(1, 6)]].to_numpy(),
    }


def f64_probs(sd, alg, obs, i):
    """Agent i's action probabilities at the last of `obs` (its input
    sequence from the episode start), computed in float64 with numpy from
    the tensors `sd`: the exact-arithmetic reference for a near tie."""
    t = {k: v.detach().double().numpy() for k, v in sd.items() if k.startswith(f'{i}.')}
    fc, lstm = (f'{i}.fc_layer_a', f'{i}.lstm_layer_a') if alg == 'macacc' else (f'{i}.fc_layer', f'{i}.lstm_layer')
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))
    n_h = t[f'{lstm}.weight_hh'].shape[1]
    h, c = np.zeros(n_h), np.zeros(n_h)
    for ob in obs:
        x = np.maximum(t[f'{fc}.weight'] @ np.asarray(ob, dtype=np.float64) + t[f'{fc}.bias'], 0.0)
        z = (t[f'{lstm}.weight_ih'] @ x + t[f'{lstm}.bias_ih'] + t[f'{lstm}.weight_hh'] @ h
             + t[f'{lstm}.bias_hh'])
        zi, zf, zg, zo = np.split(z, 4)
        c = sig(zf) * c + sig(zi) * np.tanh(zg)
        h = sig(zo) * np.tanh(c)
    logits = t[f'{i}.actor_head.weight'] @ h + t[f'{i}.actor_head.bias']
    e = np.exp(logits - logits.max())
    return e / e.sum()


def compare_actions(ref, ours, n, label, sd=None, alg=None):
    """Step-by-step action comparison; returns True when all agree (or the
    first divergence is a float rounding near-tie, unless --strict)."""
    ra = np.array(ref['a'])
    steps = min(len(ra), len(ours['a']))
    ok = len(ra) == len(ours['a'])
    if not ok:
        log(f'  [{label}] episode lengths differ: reference {len(ra)} steps, macacc {len(ours["a"])}')
    diff = np.nonzero((ra[:steps] != ours['a'][:steps]).any(axis=1))[0]
    h_err = np.max(np.abs(np.array(ref['h'])[:steps + 1] - ours['h'][:steps + 1]))
    v_err = np.max(np.abs(np.array(ref['v'])[:steps + 1] - ours['v'][:steps + 1]))
    own = np.array([[o[:5] for o in ob] for ob in ref['ob'][:steps + 1]]).reshape(steps + 1, -1)
    o_err = np.max(np.abs(own - ours['o'][:steps + 1]))
    counts = np.bincount(ra[:steps].ravel(), minlength=4)
    STATS['episodes'] += 1
    STATS['steps'] += steps
    srt = np.sort(np.array(ref['p'][:steps]), axis=-1)
    margin = srt[..., -1] - srt[..., -2]  # closeness of each argmax to a tie
    switches = int((ra[1:steps] != ra[:steps - 1]).sum())
    log(f'  [{label}] {steps} steps x {n} agents compared; reference action counts {counts.tolist()}; '
        f'{switches} action switches; smallest top-2 probability margin {margin.min():.3g}; '
        f'max |dh| {h_err:.3g} m, |dv| {v_err:.3g} m/s, |d own obs| {o_err:.3g}')
    if len(diff):
        t = diff[0]
        gaps = [abs(ref['p'][t][i][ra[t][i]] - ref['p'][t][i][ours['a'][t][i]])
                for i in range(n) if ra[t][i] != ours['a'][t][i]]
        near_tie = max(gaps) <= NEAR_TIE
        STATS['near_tie' if near_tie else 'diverged'] += 1
        log(f'  [{label}] FIRST DIVERGENCE at step {t + 1} (row {t + 1} of the CSV): '
            f'reference {ra[t].tolist()} macacc {ours["a"][t].tolist()}')
        for i in range(n):
            p = ref['p'][t][i]
            srt = np.sort(p)
            mark = '  <-- differs' if ra[t][i] != ours['a'][t][i] else ''
            log(f'      agent {i}: reference f32 probs {np.array2string(p, precision=9)}, '
                f'top-2 margin {srt[-1] - srt[-2]:.3g}{mark}')
            if mark and sd is not None:
                # Inputs up to step t are the same on both sides (same actions before t).
                obs = [ob[i] for ob in ref['ob'][:t + 1]]
                p64 = f64_probs(sd, alg, obs, i)
                log(f'        float64 probs {np.array2string(p64, precision=12)} -> argmax {int(np.argmax(p64))} '
                    f'(reference chose {ra[t][i]}, macacc {ours["a"][t][i]})')
        log(f'  [{label}] {len(diff)} of {steps} steps differ in at least one action; the first is '
            + (f'a float rounding NEAR-TIE (probability gap {max(gaps):.3g} <= {NEAR_TIE:.3g})' if near_tie
               else f'NOT a near-tie (probability gap {max(gaps):.3g})'))
        return near_tie and not STRICT
    if not ok:
        STATS['diverged'] += 1
    log(f'  [{label}] actions EQUAL at every step')
    return ok


def load_into_reference(R, model, path):
    """Load a macacc model file into the reference with strict=True; report
    key and shape mismatches."""
    from safetensors import safe_open
    from safetensors.torch import load_file
    with safe_open(path, 'pt') as f:
        meta = f.metadata()
    sd = load_file(path)
    ref_sd = model.policy.state_dict()
    missing = sorted(set(ref_sd) - set(sd))
    extra = sorted(set(sd) - set(ref_sd))
    shapes = [(k, tuple(sd[k].shape), tuple(ref_sd[k].shape)) for k in sorted(set(sd) & set(ref_sd))
              if sd[k].shape != ref_sd[k].shape]
    dtypes = sorted({str(v.dtype) for v in sd.values()})
    log(f'  {path}: {len(sd)} tensors, dtypes {dtypes}, metadata {meta}')
    log(f'  reference state_dict: {len(ref_sd)} tensors; missing in file {missing}; '
        f'not in reference {extra}; shape mismatches {shapes}')
    try:
        res = model.policy.load_state_dict(sd, strict=True)
        log(f'  load_state_dict(strict=True): OK ({res})')
        return True
    except RuntimeError as e:
        log(f'  load_state_dict(strict=True) FAILED: {e}')
        return False


def run(cmd):
    log('  $ ' + ' '.join(cmd))
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.stdout.strip():
        log('    ' + p.stdout.strip().replace('\n', '\n    '))
    if p.returncode != 0:
        log(f'    exit {p.returncode}: {p.stderr.strip()}')
    return p.returncode == 0


def check_run(R, args, run_dir):
    with open(os.path.join(run_dir, 'config.toml'), 'rb') as f:
        cfg = tomllib.load(f)
    alg = cfg['train']['algorithm']
    n = cfg['env']['vehicles']
    name = os.path.basename(os.path.normpath(run_dir))
    log(f'=== {run_dir}: algorithm {alg}, {n} vehicles, scenario {cfg["env"]["scenario"]} '
        f'-> reference {REFERENCE[alg][2]} (agent = {REFERENCE[alg][0]})')
    ini = R.config(cfg)
    work = os.path.join(args.work, name)
    os.makedirs(work, exist_ok=True)
    all_ok = True

    # 1. macacc -> reference
    log('--- direction 1: macacc model -> reference policy')
    env, model = R.build(ini, alg)
    all_ok &= load_into_reference(R, model, os.path.join(run_dir, 'model.safetensors'))
    for factor in args.init_factor:
        csv = os.path.join(work, f'ours_F{factor}.csv')
        all_ok &= run([args.macacc, 'simulate', '--policy', run_dir, '--init-factor', str(factor),
                       '--output', csv])
        ours = read_csv(csv, n)
        ref = R.greedy_episode(env, model, factor, train_mode=True)
        all_ok &= compare_actions(ref, ours, n, f'{alg} trained, F={factor}', model.policy.state_dict(), alg)

    # 2. reference -> macacc
    torch = R.torch
    for perturb in args.perturb:
        log(f'--- direction 2: reference policy (reference init, perturbed by N(0, {perturb}^2)) -> macacc')
        torch.manual_seed(args.seed)
        env, model = R.build(ini, alg)
        g = torch.Generator().manual_seed(args.seed + 1)
        with torch.no_grad():
            for p in model.policy.state_dict().values():
                p.add_(perturb * torch.randn(p.shape, generator=g))
        sd = model.policy.state_dict()
        all_ok &= to_macacc(R, args, env, model, sd, run_dir, os.path.join(work, f'from_reference_p{perturb}'),
                            f'{alg} from reference p={perturb}', n, alg)
    if args.train_reference:
        log(f'--- direction 2: reference policy trained {args.train_reference} steps by the reference '
            f'Trainer, saved by its own model.save (.pt) -> macacc')
        torch.manual_seed(args.seed)
        env, model = R.build(ini, alg, total_step=args.train_reference)
        pt_dir = os.path.join(work, 'reference_trained') + '/'
        os.makedirs(pt_dir, exist_ok=True)
        pt = R.train(env, model, args.train_reference, pt_dir)
        sd = torch.load(pt, weights_only=False)['model_state_dict']
        log(f'  loaded {pt}: {len(sd)} tensors in model_state_dict')
        env, model = R.build(ini, alg)
        model.policy.load_state_dict(sd, strict=True)
        all_ok &= to_macacc(R, args, env, model, sd, run_dir, os.path.join(work, 'from_reference_trained'),
                            f'{alg} reference-trained', n, alg)
    log(f'=== {run_dir}: {"AGREE" if all_ok else "DISAGREE"}')
    return all_ok


def to_macacc(R, args, env, model, sd, run_dir, conv, label, n, alg):
    """Save reference tensors `sd` as a macacc run directory `conv` (the
    run's config.toml + model.safetensors without metadata), then compare
    `macacc simulate --policy` and `macacc evaluate` with the reference."""
    from safetensors.torch import save_file
    ok = True
    os.makedirs(conv, exist_ok=True)
    shutil.copy(os.path.join(run_dir, 'config.toml'), conv)
    sd = {k: v.detach().to(R.torch.float32).contiguous().clone() for k, v in sd.items()}
    save_file(sd, os.path.join(conv, 'model.safetensors'))  # no metadata
    log(f'  wrote {conv}/model.safetensors ({len(sd)} tensors, no metadata) + config.toml')
    for factor in args.init_factor:
        csv = os.path.join(conv, f'simulate_F{factor}.csv')
        if not run([args.macacc, 'simulate', '--policy', conv, '--init-factor', str(factor),
                    '--output', csv]):
            ok = False
            continue
        ours = read_csv(csv, n)
        ref = R.greedy_episode(env, model, factor, train_mode=True)
        ok &= compare_actions(ref, ours, n, f'{label}, F={factor}', model.policy.state_dict(), alg)
    ev = os.path.join(conv, 'eval.json')
    if run([args.macacc, 'evaluate', '--run', conv, '--episodes', str(args.episodes),
            '--output', ev]):
        with open(ev) as f:
            episodes = json.load(f)['episodes']
        worst = 0.0
        for e in episodes:
            ref = R.greedy_episode(env, model, e['init_factor'], train_mode=False)
            ref_reward = float(np.mean(ref['r']))
            rel = abs(ref_reward - e['reward']) / max(1.0, abs(ref_reward))
            worst = max(worst, rel)
            if rel > 1e-9 or len(ref['r']) != e['steps']:
                log(f'  evaluate seed {e["seed"]} F={e["init_factor"]!r}: macacc {e["reward"]:.10g} '
                    f'({e["steps"]} steps) vs reference {ref_reward:.10g} ({len(ref["r"])} steps); '
                    f'replaying it with simulate:')
                # Actions do not depend on the reward mode, so simulate shows where they part.
                csv = os.path.join(conv, f'simulate_seed{e["seed"]}.csv')
                run([args.macacc, 'simulate', '--policy', conv, '--init-factor', repr(e['init_factor']),
                     '--output', csv])
                ref_train = R.greedy_episode(env, model, e['init_factor'], train_mode=True)
                ok &= compare_actions(ref_train, read_csv(csv, n), n, f'{label}, seed {e["seed"]}',
                                      model.policy.state_dict(), alg)
        log(f'  [{label}] evaluate: {len(episodes)} episodes, per-episode mean test reward vs reference '
            f'from the same init factor: worst relative difference {worst:.3g}')
    else:
        ok = False
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--ref-src', required=True, help='extracted reference repository')
    ap.add_argument('--macacc', default='target/release/macacc', help='macacc binary')
    ap.add_argument('--run', action='append', required=True, help='macacc run directory (repeatable)')
    ap.add_argument('--work', default='/tmp/interop/check', help='scratch directory')
    ap.add_argument('--init-factor', type=float, action='append',
                    help='initial factors to simulate (default 2.0, 1.73, 2.45)')
    ap.add_argument('--episodes', type=int, default=10, help='evaluate episodes in direction 2')
    ap.add_argument('--perturb', type=float, action='append',
                    help='std of the noise added to every reference tensor in direction 2 '
                         '(repeatable; default 0, 0.1, 0.3)')
    ap.add_argument('--train-reference', type=int, default=0, metavar='STEPS',
                    help='also train the reference for STEPS steps with its own Trainer, save it '
                         'with its own model.save and check the converted checkpoint in macacc')
    ap.add_argument('--seed', type=int, default=0, help='torch seed for direction 2')
    ap.add_argument('--strict', action='store_true', help='fail on float rounding near-ties too')
    args = ap.parse_args()
    args.init_factor = args.init_factor or [2.0, 1.73, 2.45]
    args.perturb = args.perturb if args.perturb is not None else [0.0, 0.1, 0.3]
    args.macacc = os.path.abspath(args.macacc)
    global STRICT
    STRICT = args.strict
    R = Reference(args.ref_src)
    R.torch.set_num_threads(1)
    ok = all([check_run(R, args, d) for d in args.run])
    log(f'action comparisons: {STATS["episodes"]} episodes, {STATS["steps"]} steps; '
        f'{STATS["near_tie"]} episodes part at a float rounding near-tie, '
        f'{STATS["diverged"]} episodes diverge otherwise')
    log('ALL AGREE' if ok else 'SOME COMPARISONS DISAGREE')
    sys.exit(0 if ok else 1)


if __name__ == '__main__':
    main()
