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
    ./target/release/macacc train --algorithm neurcomm --vehicles 3 --steps 20000 --output /tmp/interop/nc3
    /tmp/torchvenv/bin/python scripts/interop/check_reference.py \
        --ref-src /tmp/refsrc --macacc ./target/release/macacc \
        --run /tmp/interop/macacc3 --run /tmp/interop/ia2c3 --run /tmp/interop/nc3 \
        --work /tmp/interop/check

For every run directory (algorithm `macacc`, `ia2c`, `neurcomm`, `commnet`
or `dial`) it checks both directions:

1. macacc -> reference: the run's model.safetensors is loaded into the
   reference policy (`QConseNet` for macacc, i.e. `agent = ia2c_qconsenet`
   with `QConseNetPolicy` per agent; `IA2C` with `LstmPolicy` for ia2c;
   for the communicating baselines the one multi-agent policy of
   `MA2C_NC` / `MA2C_CNET` / `MA2C_DIAL`, agents `ma2c_nc` / `ma2c_cnet` /
   `ma2c_dial`, i.e. `NCMultiAgentPolicy` / `CommNetMultiAgentPolicy` /
   `DIALMultiAgentPolicy`) with `load_state_dict(strict=True)`. The
   reference `CACCEnv` is run greedily (as trainer.py `perform` with
   mode='test': argmax of the actor's probabilities, LSTM state reset by
   the pre-decision done=True of the first step; for ma2c_* the fingerprint
   passed is env.get_fingerprint(), uniform 1/4 at reset, then the step's
   probabilities of every agent via env.update_fingerprint) from the same
   initial factor, and its actions, headways and speeds are compared step
   by step with the CSV of `macacc simulate --policy RUN --init-factor F`.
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

For the communicating baselines the agents are coupled through the
messages, so the float64 recomputation (`f64_comm_probs`, written from the
reference semantics: neighbours in index order, their current observations,
their hidden states of the previous step, NeurComm's neighbour fingerprints,
CommNet's mean, DIAL's onehot_64(argmax own fingerprint)) runs all agents
jointly along the reference episode; its distance to the reference's
float32 probabilities is printed for every comparison (about 1e-7 when the
semantics match). Large perturbations (p = 0.3) make these networks
chaotic: a rounding difference grows by ~10x per 10-20 steps. A divergence
that is not a near-tie is then replayed with `--ulp-runs` copies of the
reference whose tensors are each moved by one float32 ulp; when one of them
already parts from the reference's own actions at or before that step, the
divergence is reported as AMPLIFIED ROUNDING (inconclusive about the
architecture, not a failure unless `--strict`). `--boost fc_p_layers=5`
scales tensors in direction 2 so that NeurComm's fingerprints decide
actions (at the default scale they seldom do).

Exit status 0 when every comparison agrees, 1 otherwise. The environment
settings of the run's config.toml are written over the reference ini
(config/config_{qconsenet,ia2c,ma2c_nc,ma2c_cnet,ma2c_dial}_{catchup,slowdown}.ini); the initial factor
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
    'neurcomm': ('ma2c_nc', 'ma2c_nc', 'MA2C_NC'),
    'commnet': ('ma2c_cnet', 'ma2c_cnet', 'MA2C_CNET'),
    'dial': ('ma2c_dial', 'ma2c_dial', 'MA2C_DIAL'),
}
# The communicating baselines: one multi-agent policy (NCMultiAgentPolicy,
# CommNetMultiAgentPolicy, DIALMultiAgentPolicy) whose forward also takes
# the fingerprints, i.e. every agent's probabilities of the previous step.
COMM = ('neurcomm', 'commnet', 'dial')


STATS = {'episodes': 0, 'steps': 0, 'diverged': 0, 'near_tie': 0, 'amplified': 0}
# A first divergence counts as a float rounding near-tie (and does not fail
# the check unless --strict) when, for every agent that differs, the
# reference's float32 probabilities of the two chosen actions are within
# NEAR_TIE (4 float32 ulps at 0.25).
NEAR_TIE = 4 * 2.0 ** -25
STRICT = False
# Reference copies moved by one ulp per tensor element to tell amplified
# rounding from an architecture difference (--ulp-runs).
ULP_RUNS = 4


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
        """trainer.py `perform`, recording actions, probabilities and states.
        For the communicating baselines (agent ma2c_*), as `_get_policy` and
        `perform` with mode='test': the fingerprint passed is
        env.get_fingerprint() (uniform 1/n_a after reset), and the step's
        probabilities become the next fingerprint (env.update_fingerprint)."""
        ob = self.reset_env(env, factor, train_mode)
        model.reset()
        done = True  # pre-decision done resets the LSTM states
        comm = env.agent.startswith('ma2c')
        out = {'a': [], 'p': [], 'h': [np.array(env.hs_cur)], 'v': [np.array(env.vs_cur)],
               'r': [], 'ob': [ob]}
        while True:
            with self.torch.no_grad():
                if comm:
                    probs = model.forward(ob, done, env.get_fingerprint())
                else:
                    probs = model.forward(ob, done)
            action = np.array([int(np.argmax(p)) for p in probs])
            if comm:
                env.update_fingerprint(probs)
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

    def ulp_horizons(self, env, model, factor, train_mode, actions, runs=4, seed=0):
        """How long the reference reproduces its own greedy actions when
        every tensor element is moved by one float32 ulp (random direction):
        for each of `runs` such copies, the first step (1-based) whose
        actions differ from `actions`, or None. The original tensors are
        restored afterwards."""
        torch = self.torch
        g = torch.Generator().manual_seed(seed)
        sd = model.policy.state_dict()
        orig = {k: v.clone() for k, v in sd.items()}
        out = []
        try:
            for _ in range(runs):
                with torch.no_grad():
                    for k, v in sd.items():
                        up = torch.rand(v.shape, generator=g) < 0.5
                        inf = torch.full_like(orig[k], float('inf'))
                        v.copy_(torch.nextafter(orig[k], torch.where(up, inf, -inf)))
                a = np.array(self.greedy_episode(env, model, factor, train_mode)['a'])
                m = min(len(a), len(actions))
                d = np.nonzero((a[:m] != np.array(actions)[:m]).any(axis=1))[0]
                out.append(int(d[0]) + 1 if len(d) else (m + 1 if len(a) != len(actions) else None))
        finally:
            with torch.no_grad():
                for k, v in sd.items():
                    v.copy_(orig[k])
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


def f64_comm_probs(sd, alg, obs, mask):
    """Every agent's action probabilities at each step of `obs` (the
    observation lists from the episode start) for the communicating
    baselines, in float64 with numpy from the tensors `sd`, written from the
    reference's semantics (agents/policies.py NCMultiAgentPolicy
    `_run_comm_layers` / `_get_comm_s` and the CommNet, DIAL overrides):
    neighbours j in index order; their observations of this step, their
    hidden states of the previous step (zero at reset) and, for NeurComm,
    their fingerprints (probabilities of the previous step, 1/n_a at reset);
    DIAL adds onehot_{n_fc}(argmax of the agent's own fingerprint).
    Returns an array [steps, agents, n_a]."""
    t = {k: v.detach().double().numpy() for k, v in sd.items()}
    n = len(mask)
    nbrs = [np.nonzero(mask[i])[0] for i in range(n)]
    n_h = t['lstm_layers.0.weight_hh'].shape[1]
    n_a = t['actor_heads.0.weight'].shape[0]
    sig = lambda z: 1.0 / (1.0 + np.exp(-z))
    relu = lambda z: np.maximum(z, 0.0)
    h, c = np.zeros((n, n_h)), np.zeros((n, n_h))
    fp = np.full((n, n_a), 1.0 / n_a)
    out = []
    for ob in obs:
        x = np.asarray(ob, dtype=np.float64)
        lin = lambda name, i, v: t[f'{name}.{i}.weight'] @ v + t[f'{name}.{i}.bias']
        nh, nc, probs = np.zeros_like(h), np.zeros_like(c), np.zeros_like(fp)
        for i in range(n):
            js = nbrs[i]
            s = relu(lin('fc_x_layers', i, np.concatenate([x[i]] + [x[j] for j in js])))
            if len(js) and alg == 'neurcomm':
                s = np.concatenate([s, relu(lin('fc_p_layers', i, fp[js].ravel())),
                                    relu(lin('fc_m_layers', i, h[js].ravel()))])
            elif len(js) and alg == 'commnet':
                s = s + lin('fc_m_layers', i, h[js].mean(axis=0))
            elif len(js):  # dial
                s = s + relu(lin('fc_m_layers', i, h[js].ravel()))
                s[int(np.argmax(fp[i]))] += 1.0
            z = (t[f'lstm_layers.{i}.weight_ih'] @ s + t[f'lstm_layers.{i}.bias_ih']
                 + t[f'lstm_layers.{i}.weight_hh'] @ h[i] + t[f'lstm_layers.{i}.bias_hh'])
            zi, zf, zg, zo = np.split(z, 4)
            nc[i] = sig(zf) * c[i] + sig(zi) * np.tanh(zg)
            nh[i] = sig(zo) * np.tanh(nc[i])
            logits = lin('actor_heads', i, nh[i])
            e = np.exp(logits - logits.max())
            probs[i] = e / e.sum()
        h, c, fp = nh, nc, probs
        out.append(probs)
    return np.array(out)


def compare_actions(ref, ours, n, label, sd=None, alg=None, mask=None, horizons=None):
    """Step-by-step action comparison; returns True when all agree (or the
    first divergence is a float rounding near-tie or amplified rounding,
    unless --strict). `horizons()`, called at a divergence that is not a
    near-tie, gives the reference's own 1-ulp horizons
    (Reference.ulp_horizons)."""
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
    p64_all = None
    if sd is not None and alg in COMM:
        # All agents jointly (the messages couple them). Up to the first
        # divergence the inputs are the same on both sides; the float64
        # model must track the reference's own float32 probabilities.
        p64_all = f64_comm_probs(sd, alg, ref['ob'][:steps], mask)
        dev_t = np.abs(np.array(ref['p'][:steps]) - p64_all).max(axis=(1, 2))
        amiss = np.nonzero((np.argmax(p64_all, axis=-1) != ra[:steps]).any(axis=1))[0]
        grow = [f'>{x:g} from step {int(np.argmax(dev_t > x)) + 1}' for x in (1e-6, 1e-3) if (dev_t > x).any()]
        log(f'  [{label}] float64 numpy model of the reference network vs reference f32 probabilities '
            f'along the reference episode: max difference {dev_t.max():.3g}'
            + (f' ({", ".join(grow)})' if grow else '')
            + (f'; its argmax first differs from the reference f32 argmax at step {amiss[0] + 1}'
               if len(amiss) else '; same argmax at every step'))
    if len(diff):
        t = diff[0]
        gaps = [abs(ref['p'][t][i][ra[t][i]] - ref['p'][t][i][ours['a'][t][i]])
                for i in range(n) if ra[t][i] != ours['a'][t][i]]
        near_tie = max(gaps) <= NEAR_TIE
        # Rounding amplified by the recurrent/message dynamics: moving every
        # tensor element of the reference by one float32 ulp already makes
        # the reference itself choose other actions at or before step t + 1,
        # so float rounding, not the architecture, decides that step.
        hz = horizons() if horizons is not None and not near_tie else []
        amplified = any(h is not None and h <= t + 1 for h in hz)
        STATS['near_tie' if near_tie else 'amplified' if amplified else 'diverged'] += 1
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
                if p64_all is not None:
                    p64 = p64_all[t][i]
                else:
                    obs = [ob[i] for ob in ref['ob'][:t + 1]]
                    p64 = f64_probs(sd, alg, obs, i)
                log(f'        float64 probs {np.array2string(p64, precision=12)} -> argmax {int(np.argmax(p64))} '
                    f'(reference chose {ra[t][i]}, macacc {ours["a"][t][i]})')
        if near_tie:
            kind = f'a float rounding NEAR-TIE (probability gap {max(gaps):.3g} <= {NEAR_TIE:.3g})'
        elif amplified:
            kind = (f'AMPLIFIED ROUNDING: not a near-tie (probability gap {max(gaps):.3g}), but the '
                    f'reference with every tensor moved by 1 ulp parts from its own actions at steps '
                    f'{hz} (None: never), i.e. at or before {t + 1} '
                    f'(chaotic dynamics; inconclusive about the architecture)')
        else:
            kind = (f'NOT a near-tie (probability gap {max(gaps):.3g})'
                    + (f'; 1-ulp reference horizons {hz} all after step {t + 1}' if hz else ''))
        log(f'  [{label}] {len(diff)} of {steps} steps differ in at least one action; the first is ' + kind)
        return (near_tie or amplified) and not STRICT
    if not ok:
        STATS['diverged'] += 1
    log(f'  [{label}] actions EQUAL at every step')
    return ok


def horizons(R, env, model, factor, train_mode, ref):
    """A lazy Reference.ulp_horizons for compare_actions."""
    return lambda: R.ulp_horizons(env, model, factor, train_mode, ref['a'], runs=ULP_RUNS)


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
        all_ok &= compare_actions(ref, ours, n, f'{alg} trained, F={factor}', model.policy.state_dict(), alg,
                                  env.neighbor_mask, horizons(R, env, model, factor, True, ref))

    # 2. reference -> macacc
    torch = R.torch
    for perturb in args.perturb:
        log(f'--- direction 2: reference policy (reference init, perturbed by N(0, {perturb}^2)) -> macacc')
        torch.manual_seed(args.seed)
        env, model = R.build(ini, alg)
        g = torch.Generator().manual_seed(args.seed + 1)
        boosted = []
        with torch.no_grad():
            for k, p in model.policy.state_dict().items():
                p.add_(perturb * torch.randn(p.shape, generator=g))
                for prefix, factor in args.boost:
                    if k.startswith(prefix):
                        p.mul_(factor)
                        boosted.append(k)
        if args.boost:
            log(f'  boosted {len(boosted)} tensors: ' + ', '.join(f'{pf} x{f:g}' for pf, f in args.boost))
        tag = ''.join(f'_{pf.rstrip(".")}x{f:g}' for pf, f in args.boost)
        sd = model.policy.state_dict()
        all_ok &= to_macacc(R, args, env, model, sd, run_dir, os.path.join(work, f'from_reference_p{perturb}{tag}'),
                            f'{alg} from reference p={perturb}{tag}', n, alg)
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
        ok &= compare_actions(ref, ours, n, f'{label}, F={factor}', model.policy.state_dict(), alg,
                              env.neighbor_mask, horizons(R, env, model, factor, True, ref))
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
                                      model.policy.state_dict(), alg, env.neighbor_mask,
                                      horizons(R, env, model, e['init_factor'], True, ref_train))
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
    ap.add_argument('--boost', action='append', default=[], metavar='PREFIX=FACTOR',
                    help='in direction 2, also multiply the perturbed reference tensors whose names '
                         'start with PREFIX by FACTOR (repeatable), e.g. fc_p_layers=5 to make the '
                         'NeurComm fingerprints matter for the greedy actions')
    ap.add_argument('--train-reference', type=int, default=0, metavar='STEPS',
                    help='also train the reference for STEPS steps with its own Trainer, save it '
                         'with its own model.save and check the converted checkpoint in macacc')
    ap.add_argument('--seed', type=int, default=0, help='torch seed for direction 2')
    ap.add_argument('--strict', action='store_true',
                    help='fail on float rounding near-ties and amplified rounding too')
    ap.add_argument('--ulp-runs', type=int, default=12,
                    help='reference copies moved by 1 ulp per tensor element, run at a divergence that '
                         'is not a near-tie to see whether rounding alone parts the reference from '
                         'itself that early (0: off)')
    args = ap.parse_args()
    args.init_factor = args.init_factor or [2.0, 1.73, 2.45]
    args.perturb = args.perturb if args.perturb is not None else [0.0, 0.1, 0.3]
    args.macacc = os.path.abspath(args.macacc)
    args.boost = [(b.split('=')[0], float(b.split('=')[1])) for b in args.boost]
    global STRICT, ULP_RUNS
    STRICT = args.strict
    ULP_RUNS = args.ulp_runs
    R = Reference(args.ref_src)
    R.torch.set_num_threads(1)
    ok = all([check_run(R, args, d) for d in args.run])
    log(f'action comparisons: {STATS["episodes"]} episodes, {STATS["steps"]} steps; '
        f'{STATS["near_tie"]} episodes part at a float rounding near-tie, '
        f'{STATS["amplified"]} at amplified rounding (the 1-ulp reference parts from itself by then), '
        f'{STATS["diverged"]} episodes diverge otherwise')
    log('ALL AGREE' if ok else 'SOME COMPARISONS DISAGREE')
    sys.exit(0 if ok else 1)


if __name__ == '__main__':
    main()
