#!/usr/bin/env python3
"""Update equivalence check: macacc's traced batch updates redone by the
reference trainer's own PyTorch code (DongChen06/MACACC).

README
------
This script is a manual check, not part of `cargo test` or CI. It needs
Python 3.11+ with torch (CPU is enough), numpy and safetensors, update
traces written by `macacc train ... --trace-updates K` (format:
docs/trace.md) and an extracted copy of the reference repository, e.g.

    python3 -m venv /tmp/torchvenv
    /tmp/torchvenv/bin/pip install torch numpy safetensors
    mkdir -p /tmp/refsrc && git -C /path/to/MACACC archive HEAD | tar -x -C /tmp/refsrc
    ./target/release/macacc train --algorithm macacc --quantize 1 --steps 600 \\
        --trace-updates 5 --output /tmp/interop/q1
    /tmp/torchvenv/bin/python scripts/interop/check_update.py \\
        --ref-src /tmp/refsrc --trace /tmp/interop/q1 [--trace RUN2 ...] --updates 5

    # plumbing self-test without macacc (synthetic traces made by the
    # reference itself, numpy-derived returns and consensus, and a
    # negative control that must be reported as a disagreement):
    /tmp/torchvenv/bin/python scripts/interop/check_update.py --ref-src /tmp/refsrc --self-test

For every traced update (`--trace` takes a run directory or its trace/
folder; the first `--updates` updates are checked) the script

1. builds the reference agent class of the trace's algorithm (ia2c IA2C,
   fprint IA2C_FP, consensus IA2C_CU, macacc QConseNet, neurcomm MA2C_NC,
   commnet MA2C_CNET, dial MA2C_DIAL) with the trace's neighbourhoods and
   settings, loads `before.*` with `load_state_dict(strict=True)`, sets the
   RMSprop state (`square_avg` from `opt.*`, `step` from
   `optimizer_steps`) and the recurrent states at the batch start
   (`states_bw`, and `states_bw_a` / `states_bw_c` for QConseNetPolicy);
2. fills the reference's transition buffers through the reference's own
   `add_transition` with the traced batch and the *raw* environment
   rewards `batch.env_rewards` (the reference divides by reward_norm and
   mixes spatially inside its buffers), the buffers' first pre-step done
   being `batch_starts_episode`, and the bootstrap values as `Rends`;
3. calls the reference's own `backward` (its loss, one global
   `clip_grad_norm_` over all parameters, one RMSprop, then its consensus:
   IA2C_CU's sequential `consensus_update`, QConseNet's QMACACC(1) with
   `self.r` and `self.epsilon` from the trace and `torch.rand` replaced by
   the trace's `draws.*` so that the reference's own comparison
   `rand > |w|/r` decides each level);
4. compares, per tensor, the reference's parameters after its optimizer
   step with `stepped.*` and after its consensus with `after.*`: max
   absolute difference, tensor-relative (max|ref - trace| / max|trace|)
   and scaled (max|ref - trace| / the agent's parameter scale, the largest
   |before| over its tensors), and prints a verdict per update: AGREE when
   every `stepped.*`/`after.*` tensor is within `--tol` (1e-5) scaled, else
   DISAGREE with the worst. (Tensor-relative is printed, not decisive: where
   RMSprop's step nearly cancels a small parameter, one float32 ulp of the
   operands is a large part of the result.)

Diagnostics printed on the way (not part of the verdict): returns and
advantages of the reference buffers against `batch.i.returns` /
`batch.i.advantages`; the rollout values the reference's own `forward`
gives on the batch (its second recurrent step for the value of shared-trunk
policies), from the traced acting state `batch.i.state_fw` / `state_fw_c`,
against `batch.i.values`, per step; the acting state the reference carries
into the next traced batch of the episode (the batch's steps, then the
bootstrap's policy and value calls with the pre-update weights) against
that batch's `state_fw` / `state_fw_c`, with controls (no bootstrap step,
one call only, post-update weights), and the header's bootstrap values; loss terms, per-agent and global
gradient norms and `grad.*` against the trace; the values sent in the
consensus round against `sent.*`; the recurrent state the reference carries
to the next batch against the next trace's `batch.i.state`.

When the trace's reference switches (header `settings.reference`) are not
all on, macacc departs from the reference by design (SPEC section 10), and
the plain replay is expected to differ. The script then also runs a
*departure model*: the same reference code with exactly the documented
departures patched in (per-agent gradient clipping for the decentralised
methods, ConseNet's simultaneous mean, the paper's unbiased quantizer with
r = ||x||_inf, MACACC's full-precision eq. 8 through the reference's own
aggregation loop with an identity quantizer), and the verdict is taken from
it: a switches-off update agrees when the departure model agrees, i.e. the
plain reference differs only where and how SPEC 10 says. `macacc` traces
with `quantize = 0` always need the identity-quantizer adaptation (the
published reference runs only QMACACC(1)); the report says so.

Exit status: 0 when every checked update agrees, 1 otherwise, 2 on unusable
input. `--json FILE` writes a per-update summary.
"""

import argparse
import configparser
import contextlib
import glob
import json
import os
import re
import sys
import tomllib

import numpy as np

# macacc CLI name -> reference model class (agents/models.py).
CLASSES = {
    'ia2c': 'IA2C',
    'fprint': 'IA2C_FP',
    'consensus': 'IA2C_CU',
    'macacc': 'QConseNet',
    'neurcomm': 'MA2C_NC',
    'commnet': 'MA2C_CNET',
    'dial': 'MA2C_DIAL',
}
# One reference policy module for all agents, buffers in
# MultiAgentOnPolicyBuffer, fingerprints in the batch.
MULTI = ('consensus', 'neurcomm', 'commnet', 'dial')
# The decentralised methods, which macacc clips per agent (SPEC 10 item 4).
DECENTRALISED = ('ia2c', 'fprint', 'consensus', 'macacc')
# QConseNet's consensus block, in lstm_layer_c.parameters() order (the k of
# its self.r[k]).
LSTM_PARTS = ('weight_ih', 'weight_hh', 'bias_ih', 'bias_hh')


def log(*a, **kw):
    print(*a, flush=True, **kw)


class TraceError(Exception):
    """A trace that does not have what the check needs."""


# ---------------------------------------------------------------- traces


def trace_files(path):
    """The update headers under a run directory or a trace directory."""
    d = os.path.join(path, 'trace') if os.path.isdir(os.path.join(path, 'trace')) else path
    files = sorted(glob.glob(os.path.join(d, 'update-*.json')))
    if not files:
        raise TraceError(f'{path}: no update-*.json (expected a run directory holding trace/, '
                         f'or the trace directory itself)')
    return d, files


def load_update(header_path):
    from safetensors.torch import load_file
    with open(header_path) as f:
        h = json.load(f)
    if h.get('format') != 'macacc-update-trace':
        raise TraceError(f'{header_path}: format {h.get("format")!r}, expected "macacc-update-trace"')
    if h.get('version') != 1:
        raise TraceError(f'{header_path}: version {h.get("version")!r}; this script reads version 1')
    st = header_path[:-len('.json')] + '.safetensors'
    if not os.path.exists(st):
        raise TraceError(f'{header_path}: its tensor file {st} is missing')
    return h, load_file(st)


def run_scenario(trace_dir):
    """Scenario and vehicles from the run's config.toml, when there is one."""
    for cand in (os.path.join(trace_dir, '..', 'config.toml'), os.path.join(trace_dir, 'config.toml')):
        if os.path.exists(cand):
            with open(cand, 'rb') as f:
                cfg = tomllib.load(f)
            env = cfg.get('env', {})
            return env.get('scenario', '?')
    return '?'


def switches(h):
    """What macacc ran, from the header: (global clip, sequential consensus,
    reference quantizer rule, all switches on, the raw settings.reference).

    The quantizer rule is read from `consensus.quantizer.rule`; the others
    from the `settings.reference` keys (by name: *clip*, *sequential* or
    *consensus*), since docs/trace.md leaves their names to the writer."""
    ref = h.get('settings', {}).get('reference') or {}
    if not isinstance(ref, dict):
        ref = {'reference': ref}

    def flag(*words):
        hits = [bool(v) for k, v in ref.items() if any(w in k.lower() for w in words)]
        return any(hits) if hits else None

    q = (h.get('consensus') or {}).get('quantizer') or {}
    ref_quant = q['rule'] == 'reference' if 'rule' in q else flag('quant')
    glob_clip = flag('clip')
    seq = flag('sequential', 'consensus', 'in_place', 'inplace')
    # every switch that applies to this algorithm: macacc refuses the
    # rollout switch for the message-passing teams, and the others only
    # change the decentralised, ConseNet or quantized runs
    alg = h.get('algorithm')
    applies = {'global_clip': alg in DECENTRALISED,
               'sequential_consensus': alg == 'consensus',
               'rollout_value': alg not in ('neurcomm', 'commnet', 'dial'),
               'quantizer': alg == 'macacc' and bool(q)}
    all_on = bool(ref) and all(bool(v) for k, v in ref.items() if applies.get(k, True))
    return glob_clip, seq, ref_quant, all_on, ref


def quant_ranges(q):
    """The quantizer's fixed ranges [r_weight_ih, r_weight_hh, r_bias_ih,
    r_bias_hh] (None: each tensor's own infinity norm). Reads `ranges` (a
    list, docs/trace.md) or a single `range` for all four."""
    if not q:
        return None
    r = q.get('ranges')
    if r is None:
        r = q.get('range')
    if r is None:
        return None
    if isinstance(r, (int, float)):
        return [float(r)] * len(LSTM_PARTS)
    if len(r) != len(LSTM_PARTS):
        raise TraceError(f'quantizer ranges {r}: expected {len(LSTM_PARTS)} values ({", ".join(LSTM_PARTS)})')
    return [float(x) for x in r]


# ----------------------------------------------------------- reference


class Reference:
    """The reference modules, imported from an extracted source tree."""

    def __init__(self, src):
        src = os.path.abspath(src)
        if not os.path.exists(os.path.join(src, 'agents', 'models.py')):
            raise TraceError(f'--ref-src {src}: no agents/models.py (expected an extracted '
                             f'DongChen06/MACACC tree)')
        sys.path.insert(0, src)
        import torch
        from agents import models, utils
        self.torch = torch
        self.models = models
        self.utils = utils


def agent_of(name):
    """Agent index of a reference state_dict key: `{i}.x` (IA2C family) or
    `layers.{i}.x` (one multi-agent module)."""
    m = re.match(r'^(\d+)\.', name) or re.match(r'^[A-Za-z_]+\.(\d+)\.', name)
    if not m:
        raise TraceError(f'parameter {name!r}: cannot tell its agent')
    return int(m.group(1))


def distances(neighbors):
    """Hop distances on the neighbour graph (the reference's distance_mask:
    |i - j| on the vehicle chain)."""
    n = len(neighbors)
    d = np.full((n, n), -1, dtype=int)
    for s in range(n):
        d[s, s] = 0
        frontier = [s]
        while frontier:
            nxt = []
            for u in frontier:
                for v in neighbors[u]:
                    if d[s, v] < 0:
                        d[s, v] = d[s, u] + 1
                        nxt.append(v)
            frontier = nxt
    if (d < 0).any():
        raise TraceError('neighbour graph is not connected')
    return d


def model_config(h, t, alg):
    s = h['settings']
    lstm = [k for k in t if k.startswith('before.') and k.endswith('weight_hh')]
    fc = [k for k in t if k.startswith('before.') and re.search(r'fc(_x)?_layers?(_a)?\.(\d+\.)?weight$', k)]
    if not lstm or not fc:
        raise TraceError('cannot find the LSTM and input layers among before.* to size the model')
    n_lstm = int(t[lstm[0]].shape[1])
    n_fc = int(t[fc[0]].shape[0])
    ini = configparser.ConfigParser()
    ini['MODEL_CONFIG'] = {
        'rmsp_alpha': repr(float(s['rmsprop_alpha'])),
        'rmsp_epsilon': repr(float(s['rmsprop_eps'])),
        'max_grad_norm': repr(float(s['max_grad_norm'])),
        'gamma': repr(float(s['gamma'])),
        'lr_init': repr(float(s['lr'])),
        'lr_decay': 'constant',
        'entropy_coef': repr(float(s['entropy_coef'])),
        'value_coef': repr(float(s['value_coef'])),
        'num_lstm': str(n_lstm),
        'num_fc': str(n_fc),
        'batch_size': str(int(h['batch'])),
        'reward_norm': repr(float(s['reward_norm'])),
        'reward_clip': repr(float(s.get('reward_clip', -1))),
    }
    return ini['MODEL_CONFIG']


def n_actions(t, i):
    for k in (f'before.{i}.actor_head.bias', f'before.actor_heads.{i}.bias'):
        if k in t:
            return int(t[k].shape[0])
    raise TraceError(f'no actor head bias for agent {i} among before.*')


def build(R, h, t):
    """The reference model of the trace's algorithm, sized from the trace."""
    alg = h['algorithm']
    if alg not in CLASSES:
        raise TraceError(f'algorithm {alg!r}: this check knows {sorted(CLASSES)}')
    n = int(h['n_agents'])
    nb = h['neighbors']
    if len(nb) != n:
        raise TraceError(f'neighbors has {len(nb)} rows for {n} agents')
    mask = np.zeros((n, n), dtype=int)
    for i, js in enumerate(nb):
        for j in js:
            mask[i, j] = 1
    n_a_ls = [n_actions(t, i) for i in range(n)]
    widths = [int(t[f'batch.{i}.obs'].shape[1]) for i in range(n)]
    if alg == 'fprint':
        # IA2C_FP appends n_a per neighbour to n_s_ls[i] itself.
        n_s_ls = [widths[i] - sum(n_a_ls[j] for j in nb[i]) for i in range(n)]
    else:
        n_s_ls = widths
    cfg = model_config(h, t, alg)
    cls = getattr(R.models, CLASSES[alg])
    coop = float(h['settings']['coop_gamma'])
    # total_step = 1: _init_train makes the optimizer and buffers.
    model = cls(n_s_ls, n_a_ls, mask, distances(nb), coop, 1, cfg)
    model.lr_decay = 'constant'
    if float(h['settings'].get('critic_lr', h['settings']['lr'])) != float(h['settings']['lr']):
        log(f'  NOTE critic_lr {h["settings"]["critic_lr"]} != lr {h["settings"]["lr"]}: the reference '
            f'has one RMSprop learning rate; its critic parameters get their own param group here')
        split_critic_lr(R, model, alg, float(h['settings']['critic_lr']))
    return model


def split_critic_lr(R, model, alg, critic_lr):
    """An adaptation for `critic_lr != lr` (the paper's 2.5e-4): a second
    RMSprop param group for the critic-only parameters."""
    torch = R.torch
    named = list(model.policy.named_parameters())
    critic = [p for k, p in named if re.search(r'(_c\.|critic_head)', k)]
    ids = {id(p) for p in critic}
    other = [p for k, p in named if id(p) not in ids]
    g = model.optimizer.param_groups[0]
    model.optimizer = torch.optim.RMSprop(
        [{'params': other}, {'params': critic, 'lr': critic_lr}], g['lr'], eps=g['eps'], alpha=g['alpha'])


def load_state(R, model, h, t):
    """before.* into the policy, opt.* and the step count into RMSprop, and
    the recurrent states at the batch start."""
    torch = R.torch
    sd = {k[len('before.'):]: v.clone() for k, v in t.items() if k.startswith('before.')}
    ref_keys = set(model.policy.state_dict())
    missing, extra = sorted(ref_keys - set(sd)), sorted(set(sd) - ref_keys)
    if missing or extra:
        raise TraceError(f'before.* vs the reference state_dict: missing {missing}, not in reference {extra}')
    named = [k for a in h['agents'] for k in a['params']]
    if set(named) != ref_keys:
        raise TraceError('the header agents[].params do not name the reference state_dict keys')
    model.policy.load_state_dict(sd, strict=True)
    steps = {int(a['optimizer_steps']) for a in h['agents']}
    if len(steps) != 1:
        raise TraceError(f'agents disagree on optimizer_steps {sorted(steps)}; the reference has one RMSprop')
    step = steps.pop()
    opt = model.optimizer
    for k, p in model.policy.named_parameters():
        sa = t.get('opt.' + k)
        if sa is None:
            raise TraceError(f'opt.{k} missing')
        if step == 0 and float(sa.abs().max()) == 0.0:
            continue  # a fresh RMSprop: the reference starts from an empty state
        opt.state[p] = {'step': torch.tensor(float(step)), 'square_avg': sa.clone().to(p.dtype)}
    n = int(h['n_agents'])
    alg = h['algorithm']
    if alg in MULTI:
        model.policy.states_bw = torch.stack([t[f'batch.{i}.state'].clone() for i in range(n)])
    else:
        for i in range(n):
            pol = model.policy[i]
            if alg == 'macacc':
                if f'batch.{i}.state_c' not in t:
                    raise TraceError(f'batch.{i}.state_c missing (QConseNetPolicy has a separate critic state)')
                pol.states_bw_a = t[f'batch.{i}.state'].clone()
                pol.states_bw_c = t[f'batch.{i}.state_c'].clone()
            else:
                pol.states_bw = t[f'batch.{i}.state'].clone()


def batch_arrays(h, t):
    """The traced batch as numpy arrays, per agent, and checks of its shape."""
    n, b = int(h['n_agents']), int(h['batch'])
    g = lambda k: t[k].numpy()
    out = {'obs': [], 'nbr': [], 'act': [], 'val': [], 'fp': [], 'ret': [], 'adv': [], 'rew': []}
    dones = None
    for i in range(n):
        out['obs'].append(g(f'batch.{i}.obs'))
        out['act'].append(g(f'batch.{i}.actions').astype(np.int64))
        out['val'].append(g(f'batch.{i}.values'))
        out['ret'].append(g(f'batch.{i}.returns'))
        out['adv'].append(g(f'batch.{i}.advantages'))
        out['rew'].append(g(f'batch.{i}.rewards'))
        nb = t.get(f'batch.{i}.nbr_actions')
        out['nbr'].append(nb.numpy().astype(np.int64) if nb is not None else np.zeros((b, 0), np.int64))
        fp = t.get(f'batch.{i}.fp')
        out['fp'].append(fp.numpy() if fp is not None else None)
        d = g(f'batch.{i}.dones')
        if dones is None:
            dones = d
        elif not np.array_equal(d, dones):
            raise TraceError(f'agent {i} has other dones than agent 0 (the environment has one done)')
        if out['obs'][i].shape[0] != b:
            raise TraceError(f'batch.{i}.obs has {out["obs"][i].shape[0]} rows, header batch = {b}')
    if 'batch.env_rewards' not in t:
        raise TraceError('batch.env_rewards missing (the reference buffers mix raw rewards themselves)')
    out['env_r'] = g('batch.env_rewards').astype(np.float64)
    out['done'] = dones.astype(bool)
    return out


def fill_buffers(R, model, h, bt):
    """The traced batch through the reference's own add_transition."""
    n, b, alg = int(h['n_agents']), int(h['batch']), h['algorithm']
    start = bool(h['batch_starts_episode'])
    if alg in MULTI:
        model.trans_buffer.reset(start)
        n_a = [n_actions_from_obs(bt, i) for i in range(n)]
        for s in range(b):
            ob = np.stack([bt['obs'][i][s] for i in range(n)])
            if bt['fp'][0] is not None:
                p = np.stack([bt['fp'][i][s] for i in range(n)])
            elif alg == 'consensus':
                p = np.stack([np.full(n_a[i], 1.0 / n_a[i]) for i in range(n)])  # ConsensusPolicy ignores it
            else:
                raise TraceError(f'{alg}: batch.i.fp missing (the message-passing policies read fingerprints)')
            act = np.array([bt['act'][i][s] for i in range(n)])
            val = np.array([bt['val'][i][s] for i in range(n)], dtype=np.float32)
            model.add_transition(ob, p, act, bt['env_r'][s], val, bool(bt['done'][s]))
    else:
        for i in range(n):
            model.trans_buffer[i].reset(start)
        for s in range(b):
            ob = [bt['obs'][i][s] for i in range(n)]
            na = [bt['nbr'][i][s] for i in range(n)]
            act = np.array([bt['act'][i][s] for i in range(n)])
            val = [np.float32(bt['val'][i][s]) for i in range(n)]
            model.add_transition(ob, na, act, bt['env_r'][s], val, bool(bt['done'][s]))


def n_actions_from_obs(bt, i):
    return bt['fp'][i].shape[1] if bt['fp'][i] is not None else 4


def rends(h):
    r = []
    for a in h['agents']:
        v = a.get('bootstrap')
        r.append(0.0 if (v is None or h.get('episode_over')) else float(v))
    return np.array(r, dtype=np.float32)


# ------------------------------------------------------ patched pieces


@contextlib.contextmanager
def patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield old
    finally:
        setattr(obj, name, old)


def per_agent_clip(R, model):
    """clip_grad_norm_ applied to each agent's own parameters (macacc's
    decentralised clipping, SPEC 10 item 4), returning the global norm."""
    torch = R.torch
    orig = torch.nn.utils.clip_grad_norm_
    groups = {}
    for k, p in model.policy.named_parameters():
        groups.setdefault(agent_of(k), []).append(p)

    def clip(_params, max_norm, *a, **kw):
        norms = [orig(groups[i], max_norm) for i in sorted(groups)]
        return torch.stack(norms).pow(2).sum().sqrt()
    return clip


def simultaneous_mean(R, model):
    """ConseNet's simultaneous neighbourhood mean (SPEC 6, 10 item 3): every
    agent's LSTM parameters become the mean of the pre-consensus values."""
    torch = R.torch
    pol = model.policy

    def update():
        with torch.no_grad():
            old = [[w.detach().clone() for w in pol.lstm_layers[i].parameters()] for i in range(pol.n_agent)]
            for i in range(pol.n_agent):
                js = list(np.where(pol.neighbor_mask[i] == 1)[0])
                for k, w in enumerate(pol.lstm_layers[i].parameters()):
                    acc = old[i][k].clone()
                    for j in js:
                        acc += old[j][k]
                    w.copy_(acc / (1 + len(js)))
    return update


class Quantizer:
    """Replaces QConseNet._quantization for one update. It calls the
    reference's own method with torch.rand serving the trace's draws
    (`mode = 'reference'`), or, for the departure model and MACACC, the
    paper's unbiased rule with r = ||x||_inf (`'paper'`) or the identity
    (`'identity'`: with r = 1 the reference's `r * sign(w) * b` is w)."""

    def __init__(self, R, model, h, t, mode):
        self.R, self.model, self.h, self.t, self.mode = R, model, h, t, mode
        self.orig = model._quantization
        q = (h.get('consensus') or {}).get('quantizer') or {}
        self.n = int(q.get('n') or h.get('quantize') or 1)
        self.ranges = quant_ranges(q)
        self.calls = 0  # call c: agent c // 4, tensor c % 4
        self.sent = {}
        self.boundary = 0

    def name(self, i, k):
        return f'{i}.lstm_layer_c.{LSTM_PARTS[k]}'

    def __call__(self, wt, k, n):
        torch = self.R.torch
        i = self.calls // len(LSTM_PARTS)
        assert self.calls % len(LSTM_PARTS) == k, 'QConseNet quantized its tensors in an unexpected order'
        self.calls += 1
        name = self.name(i, k)
        if self.mode == 'identity':
            self.model.r[k] = 1.0
            bi = torch.abs(wt)
        else:
            d = self.t.get('draws.' + name)
            if d is None:
                raise TraceError(f'draws.{name} missing for a quantized update')
            if tuple(d.shape) != tuple(wt.shape):
                raise TraceError(f'draws.{name} has shape {tuple(d.shape)}, the tensor {tuple(wt.shape)}')
            if self.mode == 'reference':
                # the reference's own comparison, on the trace's draws
                served = []

                def rand(*size, **_kw):
                    if served:
                        raise TraceError('the reference asked torch.rand twice for one tensor')
                    served.append(1)
                    return d.clone()
                with patched(torch, 'rand', rand):
                    bi = self.orig(wt, k, self.n)
                # coordinates whose level depends on comparing in float32
                # rather than float64 (|w|/r rounded first)
                t32 = (torch.abs(wt) / self.model.r[k]).double()
                t64 = wt.double().abs() / float(self.model.r[k])
                self.boundary += int(((d > t32) != (d > t64)).sum())
            else:  # the paper's rule, macacc's default (SPEC 6)
                x = wt.double()
                r = float(x.abs().max()) if self.ranges is None else float(self.ranges[k])
                self.model.r[k] = r
                if r == 0.0:
                    bi = torch.zeros_like(wt)
                else:
                    tt = self.n * x.abs() / r
                    m = torch.floor(tt)
                    lev = torch.clamp(m + (d < tt - m).double(), max=self.n)
                    bi = (lev / self.n).to(wt.dtype)
        self.sent[name] = (self.model.r[k] * torch.sign(wt) * bi).detach().clone()
        return bi


# ------------------------------------------------------------- replay


def replay(R, h, t, variant):
    """Redo one traced update in the reference. variant: 'reference' (the
    reference code as published, with the trace's ranges, eps_c and draws)
    or 'departures' (with macacc's documented departures for the switches
    that are off). Returns what it saw."""
    torch = R.torch
    alg = h['algorithm']
    glob_clip, seq, ref_quant, _, _ = switches(h)
    model = build(R, h, t)
    load_state(R, model, h, t)
    bt = batch_arrays(h, t)
    fill_buffers(R, model, h, bt)
    out = {'grads': {}, 'stepped': {}, 'losses': [], 'notes': [], 'norm': None}
    names = [k for k, _ in model.policy.named_parameters()]
    params = dict(model.policy.named_parameters())

    # loss terms, in the order the policies compute them (agent order)
    def wrap_loss(pol):
        orig = pol._run_loss

        def run_loss(*a, **kw):
            pl, vl, el = orig(*a, **kw)
            out['losses'].append((float(pl.detach()), float(vl.detach()), float(el.detach())))
            return pl, vl, el
        pol._run_loss = run_loss
    for pol in (model.policy if alg not in MULTI else [model.policy]):
        wrap_loss(pol)

    # gradients before clipping, and the norm clip_grad_norm_ returned
    clip_impl = torch.nn.utils.clip_grad_norm_
    if variant == 'departures' and alg in DECENTRALISED and not glob_clip:
        clip_impl = per_agent_clip(R, model)
        out['notes'].append('per-agent gradient clipping')

    def clip(ps, max_norm, *a, **kw):
        for k in names:
            g = params[k].grad
            out['grads'][k] = torch.zeros_like(params[k]) if g is None else g.detach().clone()
        out['norm'] = float(clip_impl(ps, max_norm, *a, **kw))
        return out['norm']

    # parameters right after the optimizer step (before any consensus)
    opt_step = model.optimizer.step

    def step(*a, **kw):
        r = opt_step(*a, **kw)
        out['stepped'] = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
        return r
    model.optimizer.step = step

    quant = None
    if alg == 'macacc':
        q = (h.get('consensus') or {}).get('quantizer')
        model.epsilon = float(h['settings']['eps_c'])
        rg = quant_ranges(q)
        model.r = rg if rg is not None else list(model.r)
        if not q or int(q.get('n') or 0) == 0:
            mode = 'identity'
            out['notes'].append('full-precision eq. 8 via the reference aggregation with an identity quantizer')
        elif variant == 'departures' and not ref_quant:
            mode = 'paper'
            out['notes'].append('paper quantizer (unbiased, r = ||x||_inf unless ranges are set)')
        else:
            mode = 'reference'
        quant = Quantizer(R, model, h, t, mode)
        model._quantization = quant
    if alg == 'consensus' and variant == 'departures' and not seq:
        model.policy.consensus_update = simultaneous_mean(R, model)
        out['notes'].append('simultaneous consensus mean')

    with patched(torch.nn.utils, 'clip_grad_norm_', clip):
        model.backward(rends(h), 0)

    out['after'] = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    out['sent'] = quant.sent if quant else {}
    out['boundary'] = quant.boundary if quant else 0
    # returns and advantages the reference buffers computed
    bufs = [model.trans_buffer] if alg in MULTI else model.trans_buffer
    if alg in MULTI:
        out['returns'] = np.asarray(model.trans_buffer.Rs, dtype=np.float64)
        out['advantages'] = np.asarray(model.trans_buffer.Advs, dtype=np.float64)
    else:
        out['returns'] = np.array([np.asarray(b.Rs, dtype=np.float64) for b in bufs])
        out['advantages'] = np.array([np.asarray(b.Advs, dtype=np.float64) for b in bufs])
    # recurrent state carried to the next batch
    n = int(h['n_agents'])
    if alg in MULTI:
        out['carry'] = [model.policy.states_bw[i].detach().clone() for i in range(n)]
    elif alg == 'macacc':
        out['carry'] = [model.policy[i].states_bw_a.detach().clone() for i in range(n)]
        out['carry_c'] = [model.policy[i].states_bw_c.detach().clone() for i in range(n)]
    else:
        out['carry'] = [model.policy[i].states_bw.detach().clone() for i in range(n)]
    out['model'] = model
    return out


INDEPENDENT = ('ia2c', 'fprint', 'consensus', 'macacc')


def _set_fw(R, model, h, t, alg, start):
    """The reference's acting states at the batch start. start = 'fw': the
    trace's batch.i.state_fw / state_fw_c (the rollout's own); 'bw': the
    backward pass's batch.i.state / state_c (the older model, which then
    takes the kept bootstrap step itself)."""
    torch = R.torch
    n = int(h['n_agents'])
    a, c = ('state_fw', 'state_fw_c') if start == 'fw' else ('state', 'state_c')
    for i in range(n):
        for k in ([a, c] if alg == 'macacc' else [a]):
            if f'batch.{i}.{k}' not in t:
                raise TraceError(f'batch.{i}.{k} missing (the acting state at the batch start)')
    if alg in MULTI:
        model.policy.states_fw = torch.stack([t[f'batch.{i}.{a}'].clone() for i in range(n)])
        return
    for i in range(n):
        pol = model.policy[i]
        if alg == 'macacc':
            pol.states_fw_a = t[f'batch.{i}.{a}'].clone()
            pol.states_fw_c = t[f'batch.{i}.{c}'].clone()
        else:
            pol.states_fw = t[f'batch.{i}.{a}'].clone()


def _fw_states(model, alg, n):
    """The reference's acting states now, per agent: (trunk/actor, critic or None)."""
    if alg in MULTI:
        return [(model.policy.states_fw[i].detach().clone(), None) for i in range(n)]
    if alg == 'macacc':
        return [(model.policy[i].states_fw_a.detach().clone(), model.policy[i].states_fw_c.detach().clone())
                for i in range(n)]
    return [(model.policy[i].states_fw.detach().clone(), None) for i in range(n)]


def _step(model, alg, bt, s, done, kind, row=None):
    """One reference forward call on step s of a batch, as trainer.explore
    makes it: kind 'p' (_get_policy) or 'v' (_get_value). row: another
    batch's arrays for the bootstrap (its first observation). Returns the
    values of a 'v' call, per agent."""
    b_ = row if row is not None else bt
    n = len(b_['obs'])
    if alg in MULTI:
        ob = np.stack([b_['obs'][i][s] for i in range(n)])
        fp = (np.stack([b_['fp'][i][s] for i in range(n)]) if b_['fp'][0] is not None
              else np.full((n, n_actions_from_obs(b_, 0)), 1.0 / n_actions_from_obs(b_, 0)))
        if kind == 'p':
            model.policy.forward(ob, done, fp, None, 'p')
            return None
        act = np.array([b_['act'][i][s] for i in range(n)])
        return np.array(model.policy.forward(ob, done, fp, act, 'v'), dtype=np.float64).reshape(-1)
    out = []
    for i in range(n):
        pol = model.policy[i]
        if kind == 'p':
            pol.forward(b_['obs'][i][s], done, None, 'p')
        else:
            out.append(float(np.asarray(pol.forward(b_['obs'][i][s], done, b_['nbr'][i][s], 'v')).reshape(-1)[0]))
    return np.array(out) if out else None


def rollout_values(R, h, t, start='fw', prev=None):
    """The values the reference trainer's rollout stores for this batch: its
    own forward, as trainer.explore calls it (at each step `_get_policy`
    with the pre-decision done, state kept, then `_get_value` with the same
    done), from the acting state at the batch start and the before.*
    parameters. start='fw' starts from the trace's batch.i.state_fw /
    state_fw_c; start='bw' from batch.i.state / state_c, taking first, in
    a batch that continues an episode, the previous batch's bootstrap
    calls on the batch's first observation (its policy call, and for
    QConseNetPolicy its value call, keep their steps) with the previous
    update's before.* (`prev`, the tensors of update k-1: the bootstrap
    runs before that update), for traces that do not record the acting
    state. Returns (values [n, B], the model with its acting states after
    the batch, the batch arrays)."""
    torch = R.torch
    alg = h['algorithm']
    model = build(R, h, t)
    load_state(R, model, h, t)
    _set_fw(R, model, h, t, alg, start)
    bt = batch_arrays(h, t)
    n, b = int(h['n_agents']), int(h['batch'])
    pre = np.concatenate([[bool(h['batch_starts_episode'])], bt['done'][:-1]])
    vals = np.zeros((n, b))
    with torch.no_grad():
        if start == 'bw' and not h['batch_starts_episode']:
            if prev is None:
                raise TraceError('the batch continues an episode, and without batch.i.state_fw the kept '
                                 'bootstrap step needs the previous traced update\'s weights')
            mine = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
            model.policy.load_state_dict({k[len('before.'):]: v.clone() for k, v in prev.items()
                                          if k.startswith('before.')}, strict=True)
            _step(model, alg, bt, 0, False, 'p')
            if alg == 'macacc':
                _step(model, alg, bt, 0, False, 'v')
            model.policy.load_state_dict(mine, strict=True)
        for s in range(b):
            _step(model, alg, bt, s, bool(pre[s]), 'p')
            vals[:, s] = _step(model, alg, bt, s, bool(pre[s]), 'v')
    return vals, model, bt


def state_diff(a, b):
    return float(np.abs(a.double().numpy() - b.double().numpy()).max())


def check_rollout(R, h, t, nxt, res, prev=None):
    """(a) the reference rollout's values from batch.i.state_fw against
    batch.i.values, per step; (b) the acting state the reference carries
    into the next traced batch of the same episode (batch k's steps with
    before(k), then the bootstrap `_get_policy` and `_get_value` on batch
    k+1's first observation, still with before(k)) against that batch's
    state_fw / state_fw_c. Diagnostic: the verdict is the update's."""
    torch = R.torch
    alg = h['algorithm']
    n, b = int(h['n_agents']), int(h['batch'])
    bt_vals = np.array(batch_arrays(h, t)['val'], dtype=np.float64)
    if f'batch.0.state_fw' not in t:
        vals, _, _ = rollout_values(R, h, t, 'bw', prev)
        va, vr = diff(vals, bt_vals)
        log(f'  rollout values (no state_fw in the trace: modelled from batch.i.state plus the kept '
            f'bootstrap step) vs batch.i.values: max|d| {va:.3g} rel {vr:.3g}')
        res['values_rel'] = vr
        return
    vals, model, bt = rollout_values(R, h, t, 'fw')
    per = np.abs(vals - bt_vals).max(axis=0)  # per step, over agents
    va, vr = diff(vals, bt_vals)
    head = ' '.join(f'{x:.2g}' for x in per[:5])
    log(f'  (a) rollout values from state_fw (reference p then v per step, before.*) vs batch.i.values: '
        f'max|d| {va:.3g} (rel {vr:.3g}, max|v| {np.abs(bt_vals).max():.3g}); per step 0..4: {head}; '
        f'steps 5..{b - 1}: {per[5:].max() if b > 5 else 0.0:.2g}')
    res['values_rel'] = vr
    res['values_fw_max'] = va
    res['values_fw_steps'] = [float(x) for x in per]
    if h['batch_starts_episode']:
        # hypothesis for a first-step difference: the value call's step made
        # without the reference's done mask (for a shared trunk: a second
        # step from the policy call's state instead of from zero)
        m = build(R, h, t)
        load_state(R, m, h, t)
        _set_fw(R, m, h, t, alg, 'fw')
        with torch.no_grad():
            _step(m, alg, bt, 0, True, 'p')
            v0 = _step(m, alg, bt, 0, False, 'v')
        res['values_step0_no_mask'] = float(np.abs(v0 - bt_vals[:, 0]).max())
        log(f'  (a) step 0 (an episode\'s first): reference {per[0]:.3g}; with the value call\'s step made '
            f'without the done mask {res["values_step0_no_mask"]:.3g}')
    if nxt is None:
        return
    nh, nt = nxt
    if not (nh['update'] == h['update'] + 1 and nh['episode'] == h['episode'] and not nh['batch_starts_episode']):
        log(f'  (b) update {nh["update"]} starts an episode (or another one): no continuity to check')
        return
    if h.get('episode_over'):
        log(f'  (b) WARNING: update {h["update"]} says episode_over but update {nh["update"]} continues '
            f'episode {nh["episode"]}')
    nbt = batch_arrays(nh, nt)
    nb_start = [(nt[f'batch.{i}.state_fw'], nt.get(f'batch.{i}.state_fw_c')) for i in range(n)]

    def worst(states):
        wa = max(state_diff(states[i][0], nb_start[i][0]) for i in range(n))
        wc = (max(state_diff(states[i][1], nb_start[i][1]) for i in range(n)) if alg == 'macacc' else None)
        return wa, wc

    last_done = bool(bt['done'][-1])
    after_loop = _fw_states(model, alg, n)

    def bootstrap(weights, calls):
        """From the acting state after batch k's loop, the bootstrap calls
        (a subset of 'p', 'v') with before(k) or after(k) weights, on batch
        k+1's first observation: (acting states, the 'v' call's values)."""
        m = build(R, h, t)
        m.policy.load_state_dict({k[len(weights) + 1:]: v.clone() for k, v in t.items()
                                  if k.startswith(weights + '.')}, strict=True)
        if alg in MULTI:
            m.policy.states_fw = torch.stack([after_loop[i][0].clone() for i in range(n)])
        else:
            for i in range(n):
                if alg == 'macacc':
                    m.policy[i].states_fw_a, m.policy[i].states_fw_c = (after_loop[i][0].clone(),
                                                                        after_loop[i][1].clone())
                else:
                    m.policy[i].states_fw = after_loop[i][0].clone()
        v = None
        with torch.no_grad():
            for c in calls:
                r = _step(m, alg, bt, 0, last_done, c, row=nbt)
                v = r if r is not None else v
        return _fw_states(m, alg, n), v

    ref_states, rb = bootstrap('before', 'pv')
    hyp = {'reference (loop, then bootstrap p and v, before(k))': worst(ref_states),
           'no bootstrap step': worst(after_loop)}
    if alg == 'macacc':
        hyp['bootstrap p only (critic not stepped)'] = worst(bootstrap('before', 'p')[0])
        hyp['bootstrap v only (actor not stepped)'] = worst(bootstrap('before', 'v')[0])
    after_states, rb_after = bootstrap('after', 'pv')
    hyp['bootstrap p and v with after(k) weights'] = worst(after_states)
    ref_a, ref_c = hyp['reference (loop, then bootstrap p and v, before(k))']
    log(f'  (b) acting state carried to update {nh["update"]} vs its state_fw'
        + ('/state_fw_c' if alg == 'macacc' else '') + ' (max|d| actor/trunk'
        + (', critic' if alg == 'macacc' else '') + '):')
    for k, (wa, wc) in hyp.items():
        log(f'      {k:<52} {wa:.3g}' + (f'  {wc:.3g}' if wc is not None else ''))
    res['fw_carry'] = {k: [wa, wc] for k, (wa, wc) in hyp.items()}
    res['fw_carry_ref'] = max(ref_a, ref_c or 0.0)
    # the bootstrap value, with batch k+1's step-0 neighbour actions
    # standing in for the bootstrap's own draw (the trace does not record
    # it; only the critic head reads it)
    boot = np.array([a.get('bootstrap') if a.get('bootstrap') is not None else np.nan for a in h['agents']],
                    dtype=np.float64)
    bvals = {'reference (p then v, before(k))': rb, 'v only, before(k)': bootstrap('before', 'v')[1],
             'p then v, after(k)': rb_after, 'v only, after(k)': bootstrap('after', 'v')[1]}
    bd = {k: float(np.nanmax(np.abs(v - boot))) for k, v in bvals.items()}
    log(f'  bootstrap values on update {nh["update"]}\'s first observation (its step-0 neighbour actions) '
        f'vs header bootstrap, max|d|: ' + '; '.join(f'{k} {v:.3g}' for k, v in bd.items()))
    res['bootstrap_abs'] = bd
    # the bootstrap's own neighbour actions are not in the trace: the
    # closest header match over every neighbour-action choice, per agent,
    # tells a state or weight difference (no choice fits) from a draw
    res['bootstrap_fit'] = bootstrap_fit(R, h, t, alg, after_loop, nbt, last_done, boot)
    log(f'  bootstrap values, best over the neighbour actions the bootstrap could have drawn, max over agents '
        f'of min|d|: ' + '; '.join(f'{k} {v:.3g}' for k, v in res['bootstrap_fit'].items()))


def bootstrap_fit(R, h, t, alg, start, nbt, done, boot):
    """Per agent, min over its neighbours' actions of |reference bootstrap
    value - header bootstrap|, the bootstrap from the acting states
    `start` (after batch k's loop) on batch k+1's first observation; max
    over agents, for before(k) and after(k) weights, with and without the
    policy call first."""
    import itertools
    torch = R.torch
    n = int(h['n_agents'])
    nb = h['neighbors']
    n_a = [n_actions(t, i) for i in range(n)]
    out = {}
    for weights in ('before', 'after'):
        for calls in ('pv', 'v'):
            m = build(R, h, t)
            m.policy.load_state_dict({k[len(weights) + 1:]: v.clone() for k, v in t.items()
                                      if k.startswith(weights + '.')}, strict=True)
            if alg in MULTI:
                m.policy.states_fw = torch.stack([start[i][0].clone() for i in range(n)])
            else:
                for i in range(n):
                    if alg == 'macacc':
                        m.policy[i].states_fw_a, m.policy[i].states_fw_c = start[i][0].clone(), start[i][1].clone()
                    else:
                        m.policy[i].states_fw = start[i][0].clone()
            with torch.no_grad():
                if calls == 'pv':
                    _step(m, alg, nbt, 0, done, 'p')
                saved = _fw_states(m, alg, n)
                worst = 0.0
                for i in range(n):
                    best = float('inf')
                    for combo in itertools.product(*[range(n_a[j]) for j in nb[i]]):
                        if alg in MULTI:
                            m.policy.states_fw = torch.stack([saved[j][0].clone() for j in range(n)])
                            ob = np.stack([nbt['obs'][j][0] for j in range(n)])
                            fp = (np.stack([nbt['fp'][j][0] for j in range(n)]) if nbt['fp'][0] is not None
                                  else np.full((n, n_a[0]), 1.0 / n_a[0]))
                            act = np.array([nbt['act'][j][0] for j in range(n)])
                            for j, a in zip(nb[i], combo):
                                act[j] = a
                            v = float(np.asarray(m.policy.forward(ob, done, fp, act, 'v')).reshape(-1)[i])
                        else:
                            pol = m.policy[i]
                            if alg == 'macacc':
                                pol.states_fw_c = saved[i][1].clone()
                            v = float(np.asarray(pol.forward(nbt['obs'][i][0], done, np.array(combo, dtype=np.int64),
                                                             'v')).reshape(-1)[0])
                        best = min(best, abs(v - boot[i]))
                    worst = max(worst, best)
            out[f'{"p then v" if calls == "pv" else "v only"}, {weights}(k)'] = worst
    return out


# ------------------------------------------------------------ compare


def diff(a, b):
    """(max abs, max abs / max |b|) of two tensors."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return float('inf'), float('inf')
    if a.size == 0:
        return 0.0, 0.0
    d = float(np.abs(a - b).max())
    s = float(np.abs(b).max())
    return d, (d / s if s > 0 else (0.0 if d == 0 else float('inf')))


def where_over(rows, tol):
    """Which tensors are over tolerance, agent index dropped: e.g.
    'after only: lstm_layer_c.weight_ih x8'."""
    kinds = {}
    for r in rows:
        if max(r[3], r[6]) <= tol:
            continue
        key = re.sub(r'(^\d+\.)|(\.\d+\.)', lambda m: '.' if m.group(2) else '', r[0])
        kinds.setdefault(('stepped+after' if r[3] > tol else 'after only', key), []).append(r[0])
    if not kinds:
        return 'none'
    return '; '.join(f'{w}: {k} x{len(v)}' for (w, k), v in sorted(kinds.items()))


def agent_scales(t, names):
    """Each agent's parameter scale: the largest |before| over its tensors."""
    sc = {}
    for k in names:
        i = agent_of(k)
        sc[i] = max(sc.get(i, 0.0), float(t['before.' + k].abs().max()))
    return {i: (v if v > 0 else 1.0) for i, v in sc.items()}


def compare_params(out, t, names, tol, verbose, label, show=True):
    """Per tensor, the reference against stepped.* and after.*: max|d|,
    rel = max|d| / max|trace tensor|, and scaled = max|d| / the agent's
    parameter scale, which decides. (A tensor-relative figure is no
    measure of rounding where the result is far smaller than its operands:
    a bias at 5e-3 stepped by -5e-3 ends near 1e-6, and one float32 ulp of
    the operands is then 4e-4 of it.) Returns the worst scaled and the
    worst tensor-relative (value, tensor), and the rows."""
    sc = agent_scales(t, names)
    worst, worst_rel = (0.0, None), (0.0, None)
    rows = []
    for k in names:
        row = [k]
        for what in ('stepped', 'after'):
            key = f'{what}.{k}'
            if key not in t:
                raise TraceError(f'{key} missing')
            a, r = diff(out[what][k].numpy(), t[key].numpy())
            sd = a / sc[agent_of(k)]
            row += [a, r, sd]
            if worst[1] is None or sd > worst[0]:
                worst = (sd, key)
            if worst_rel[1] is None or r > worst_rel[0]:
                worst_rel = (r, key)
        rows.append(row)
    bad = [r for r in rows if max(r[3], r[6]) > tol]
    if verbose or (bad and show):
        log(f'    {label}: per tensor              stepped: max|d|      rel   scaled'
            f'     after: max|d|      rel   scaled')
        for r in rows if verbose else bad:
            mark = '  <-- over tolerance' if max(r[3], r[6]) > tol else ''
            log(f'      {r[0]:<34} {r[1]:9.3g} {r[2]:9.3g} {r[3]:9.3g}   {r[4]:9.3g} {r[5]:9.3g} {r[6]:9.3g}{mark}')
    return worst, worst_rel, rows


def optimizer_only(R, h, t, names):
    """torch's RMSprop applied to the trace's own grad.* (times its
    clip_scale) from before.*, against stepped.*: the optimizer semantics
    alone, free of the gradient's rounding. Worst (rel, tensor)."""
    torch = R.torch
    s = h['settings']
    scale = {i: float(a.get('clip_scale', 1.0)) for i, a in enumerate(h['agents'])}
    ps = {k: torch.nn.Parameter(t['before.' + k].clone()) for k in names}
    opt = torch.optim.RMSprop(list(ps.values()), float(s['lr']), alpha=float(s['rmsprop_alpha']),
                              eps=float(s['rmsprop_eps']))
    step = int(h['agents'][0]['optimizer_steps'])
    for k, p in ps.items():
        p.grad = t['grad.' + k] * scale[agent_of(k)]
        sa = t['opt.' + k]
        if step or float(sa.abs().max()):
            opt.state[p] = {'step': torch.tensor(float(step)), 'square_avg': sa.clone()}
    opt.step()
    return max((diff(ps[k].detach().numpy(), t['stepped.' + k].numpy())[1], k) for k in names)


def report_sent(out, t, res, label):
    """The consensus values the replay sent against the trace's sent.*."""
    sw, mism = [], 0
    for k, v in out['sent'].items():
        if 'sent.' + k in t:
            ts = t['sent.' + k].numpy()
            sw.append((diff(v.numpy(), ts)[1], k))
            mism += int((np.abs(v.numpy() - ts) > 1e-6 * np.abs(ts).max()).sum())
    if sw:
        w = max(sw)
        log(f'  sent.* ({label}, quantizing before.* with the trace draws): worst rel {w[0]:.3g} ({w[1]}), '
            f'{mism} coordinates differ; {out["boundary"]} coordinates sit where a float32 vs '
            f'float64 |w|/r changes the reference level')
        res.setdefault('sent_rel', {})[label] = w[0]


def check_update(R, h, t, nxt, args, trace_label, prev=None):
    alg = h['algorithm']
    glob_clip, seq, ref_quant, all_on, ref = switches(h)
    n = int(h['n_agents'])
    q = (h.get('consensus') or {}).get('quantizer')
    log(f'=== {trace_label}: update {h["update"]} (step {h["step"]}, episode {h["episode"]}), {alg}'
        f'{" q=" + str(h.get("quantize")) if alg == "macacc" else ""}, {n} agents, B={h["batch"]}, '
        f'starts episode {h["batch_starts_episode"]}, episode over {h["episode_over"]} '
        f'-> reference {CLASSES.get(alg)}')
    log(f'  settings.reference {json.dumps(ref)} ({"all that apply on" if all_on else "NOT all on"}); '
        f'consensus {json.dumps(h.get("consensus"))}')
    names = sorted(k[len('before.'):] for k in t if k.startswith('before.'))
    res = {'update': h['update'], 'algorithm': alg, 'quantize': h.get('quantize'), 'all_on': all_on}

    plain = replay(R, h, t, 'reference')
    # diagnostics on the plain replay
    bt = batch_arrays(h, t)
    ret_t = np.array(bt['ret'], dtype=np.float64)
    adv_t = np.array(bt['adv'], dtype=np.float64)
    ra, rr = diff(plain['returns'], ret_t)
    aa, ar = diff(plain['advantages'], adv_t)
    log(f'  returns (reference buffers from env_rewards / reward_norm) vs batch.i.returns: '
        f'max|d| {ra:.3g} rel {rr:.3g}; advantages: max|d| {aa:.3g} rel {ar:.3g}')
    res['returns_rel'] = rr
    try:
        check_rollout(R, h, t, nxt, res, prev)
    except TraceError as e:  # diagnostic only
        log(f'  rollout values: not computed ({e})')
    lw = []
    e_coef = float(h['settings']['entropy_coef'])
    v_coef = float(h['settings']['value_coef'])
    for i, (pl, vl, el) in enumerate(plain['losses']):
        tl = h['agents'][i].get('loss') or {}
        mine = {'policy': pl, 'value': vl / v_coef, 'entropy': -el / e_coef, 'total': pl + vl + el}
        for key, v in mine.items():
            if key in tl and tl[key] is not None:
                lw.append((abs(v - tl[key]) / max(abs(tl[key]), 1e-12), f'agent {i} {key}', v, tl[key]))
    if lw:
        w = max(lw)
        log(f'  loss terms: worst rel {w[0]:.3g} ({w[1]}: reference {w[2]:.9g}, trace {w[3]:.9g})')
        res['loss_rel'] = w[0]
    gn = []
    for i in range(n):
        ks = [k for k in names if agent_of(k) == i]
        ng = float(np.sqrt(sum(float((plain['grads'][k].double() ** 2).sum()) for k in ks)))
        tg = h['agents'][i].get('grad_norm')
        if tg is not None:
            gn.append((abs(ng - tg) / max(tg, 1e-12), i, ng, tg))
    if gn:
        w = max(gn)
        log(f'  per-agent grad norms: worst rel {w[0]:.3g} (agent {w[1]}: reference {w[2]:.9g}, trace {w[3]:.9g})')
    if h.get('global_grad_norm') is not None:
        all_g = float(np.sqrt(sum(float((g.double() ** 2).sum()) for g in plain['grads'].values())))
        log(f'  global grad norm: reference {all_g:.9g} (clip_grad_norm_ returned {plain["norm"]:.9g}), '
            f'trace {h["global_grad_norm"]:.9g}; max_grad_norm {h["settings"]["max_grad_norm"]}; '
            f'trace clip_scale {[round(a.get("clip_scale", 1.0), 6) for a in h["agents"]]}')
    gw = max((diff(plain['grads'][k].numpy(), t['grad.' + k].numpy())[1], k) for k in names if 'grad.' + k in t)
    log(f'  grad.* (before clipping): worst rel {gw[0]:.3g} ({gw[1]})')
    res['grad_rel'] = gw[0]
    if all('grad.' + k in t for k in names):
        ow = optimizer_only(R, h, t, names)
        log(f'  torch RMSprop on the trace\'s own grad.* x clip_scale vs stepped.*: worst rel {ow[0]:.3g} ({ow[1]})')
        res['optimizer_rel'] = ow[0]
    report_sent(plain, t, res, 'reference as published')
    if nxt is not None:
        nh, nt = nxt
        if nh['update'] == h['update'] + 1 and not nh['batch_starts_episode']:
            cw = max(diff(plain['carry'][i].numpy(), nt[f'batch.{i}.state'].numpy())[1] for i in range(n))
            extra = ''
            if 'carry_c' in plain:
                cc = max(diff(plain['carry_c'][i].numpy(), nt[f'batch.{i}.state_c'].numpy())[1] for i in range(n))
                extra = f', critic state {cc:.3g}'
                cw = max(cw, cc)
            log(f'  recurrent state the reference carries to update {nh["update"]} vs its batch.i.state: '
                f'worst rel {cw:.3g}{extra}')
            res['carry_rel'] = cw

    worst, worst_rel, prow = compare_params(plain, t, names, args.tol, args.verbose, 'reference as published',
                                            show=all_on)
    res['reference_worst'] = worst
    res['reference_worst_rel'] = worst_rel
    notes = list(plain['notes'])
    verdict_worst = worst
    if not all_on:
        dep = replay(R, h, t, 'departures')
        dworst, dworst_rel, _ = compare_params(dep, t, names, args.tol, args.verbose, 'departure model')
        res['departures_worst_rel'] = dworst_rel
        worst_rel = dworst_rel
        report_sent(dep, t, res, 'departure model')
        res['departures_worst'] = dworst
        res['departures'] = dep['notes']
        res['reference_over'] = where_over(prow, args.tol)
        log(f'  reference as published: over tolerance in {res["reference_over"]}')
        log(f'  reference as published: worst scaled {worst[0]:.3g} ({worst[1]}); departure model '
            f'[{"; ".join(dep["notes"]) or "nothing to patch"}]: worst scaled {dworst[0]:.3g} ({dworst[1]})')
        verdict_worst = dworst
        notes = dep['notes']
    ok = verdict_worst[0] <= args.tol
    res['ok'] = ok
    res['worst'] = verdict_worst
    res['worst_rel'] = worst_rel
    how = 'switches on, reference as published' if all_on else 'switches off, through the departure model'
    if notes and all_on:
        how += ' (' + '; '.join(notes) + ')'
    log(f'  VERDICT update {h["update"]}: {"AGREE" if ok else "DISAGREE"} ({how}): worst scaled '
        f'{verdict_worst[0]:.3g} in {verdict_worst[1]} (worst tensor-relative {worst_rel[0]:.3g} in {worst_rel[1]})')
    return res


def check_trace(R, args, path):
    d, files = trace_files(path)
    scen = run_scenario(d)
    results = []
    loaded = [load_update(f) for f in files[:args.updates + 1]]
    for idx in range(min(args.updates, len(loaded))):
        h, t = loaded[idx]
        nxt = loaded[idx + 1] if idx + 1 < len(loaded) else None
        # the previous traced update of the same episode (its weights take
        # the kept bootstrap step when the trace has no state_fw)
        ph = loaded[idx - 1] if idx > 0 else None
        prev = (ph[1] if ph is not None and ph[0]['update'] == h['update'] - 1
                and ph[0]['episode'] == h['episode'] else None)
        r = check_update(R, h, t, nxt, args, f'{path} ({scen})', prev)
        r['trace'] = path
        r['scenario'] = scen
        results.append(r)
    if len(loaded) < args.updates:
        log(f'  NOTE {path}: only {len(loaded)} traced updates, {args.updates} asked for')
    return results


# ---------------------------------------------------------- self-test


def self_test(R, args):
    """Synthetic traces in the documented format, made by the reference
    itself, checked back; returns and ConseNet's/QConseNet's consensus
    are set from independent numpy formulas, and one copy is corrupted by
    1e-4 in one tensor, which the check must call a disagreement."""
    import tempfile
    from safetensors.torch import save_file
    torch = R.torch
    rng = np.random.default_rng(7)
    ok = True
    base = tempfile.mkdtemp(prefix='check_update_selftest_')
    n, b, n_a = 4, 12, 4
    nb = [[1], [0, 2], [1, 3], [2]]
    cases = [(alg, q, True) for alg in CLASSES for q in ([0, 1] if alg == 'macacc' else [None])]
    # switches off: the departure model against numpy (per-agent clip and
    # RMSprop, simultaneous mean, the paper's quantizer)
    cases += [('ia2c', None, False), ('consensus', None, False), ('macacc', 1, False)]
    for alg, quantize, on in cases:
        torch.manual_seed(3)
        width = 5 if alg in MULTI else [10, 15, 15, 10]
        obs_w = ([width[i] + n_a * len(nb[i]) for i in range(n)] if alg == 'fprint' else
                 [width] * n if alg in MULTI else width)
        tens = {}
        for i in range(n):
            tens[f'batch.{i}.obs'] = torch.tensor(rng.normal(size=(b, obs_w[i])), dtype=torch.float32)
            tens[f'batch.{i}.actions'] = torch.tensor(rng.integers(0, n_a, b), dtype=torch.int64)
            tens[f'batch.{i}.nbr_actions'] = torch.tensor(rng.integers(0, n_a, (b, len(nb[i]))),
                                                          dtype=torch.int64)
            tens[f'batch.{i}.values'] = torch.tensor(rng.normal(size=b) * 0.1, dtype=torch.float32)
            tens[f'batch.{i}.fp'] = torch.tensor(rng.dirichlet(np.ones(n_a), b), dtype=torch.float32)
            tens[f'batch.{i}.state'] = torch.tensor(rng.normal(size=128) * 0.1, dtype=torch.float32)
            tens[f'batch.{i}.state_c'] = torch.tensor(rng.normal(size=128) * 0.1, dtype=torch.float32)
        done = np.zeros(b, dtype=np.float32)
        done[5] = 1.0  # an episode end inside the batch: returns restart, LSTM state resets
        env_r = rng.normal(size=(b, n)) * 100
        tens['batch.env_rewards'] = torch.tensor(env_r, dtype=torch.float32)
        env_r = tens['batch.env_rewards'].double().numpy()
        coop, norm, gamma = 0.9, 800.0, 0.99
        boot = rng.normal(size=n) * 0.1
        # independent returns: SPEC 3 (spatial mix) and 5 (discounting)
        dist = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
        for i in range(n):
            mixed = (env_r / norm * coop ** dist[i][None, :]).sum(1)
            R_, rets = float(boot[i]), []
            for s in reversed(range(b)):
                R_ = mixed[s] + gamma * R_ * (1 - done[s])
                rets.append(R_)
            rets = np.array(rets[::-1])
            tens[f'batch.{i}.dones'] = torch.tensor(done)
            tens[f'batch.{i}.rewards'] = torch.tensor(mixed, dtype=torch.float32)
            tens[f'batch.{i}.returns'] = torch.tensor(rets, dtype=torch.float32)
            tens[f'batch.{i}.advantages'] = torch.tensor(rets - tens[f'batch.{i}.values'].double().numpy(),
                                                         dtype=torch.float32)
        ranges = [0.5, 0.42, 0.3, 0.3]
        h = {'format': 'macacc-update-trace', 'version': 1, 'update': 0, 'step': b, 'episode': 0,
             'algorithm': alg, 'quantize': quantize or 0, 'n_agents': n, 'batch': b,
             'batch_starts_episode': False, 'episode_over': False, 'neighbors': nb,
             'settings': {'gamma': gamma, 'lr': 5e-4, 'critic_lr': 5e-4, 'rmsprop_alpha': 0.99,
                          'rmsprop_eps': 1e-5, 'entropy_coef': 0.05, 'value_coef': 0.5,
                          'max_grad_norm': 0.5, 'coop_gamma': coop, 'reward_norm': norm,
                          'eps_c': 0.05,
                          'reference': {'global_clip': on, 'sequential_consensus': on,
                                        'rollout_value': on, 'quantizer': on}},
             'agents': [], 'global_grad_norm': None,
             'consensus': {'rule': 'eq8' if alg == 'macacc' else 'mean' if alg == 'consensus' else None,
                           'round': 0,
                           'quantizer': (({'n': 1, 'rule': 'reference', 'ranges': ranges} if on else
                                          {'n': 1, 'rule': 'paper', 'ranges': None})
                                         if quantize else None)}}
        # a model to draw before.*; small noise on every tensor
        h_tmp = dict(h, agents=[{'params': [], 'optimizer_steps': 0} for _ in range(n)])
        model = build(R, h_tmp, {**tens, **dummy_before(R, alg, n, nb, obs_w, n_a)})
        sd = {k: (v + 0.05 * torch.randn(v.shape)).contiguous() for k, v in model.policy.state_dict().items()}
        for k, v in sd.items():
            tens['before.' + k] = v
            tens['opt.' + k] = (torch.rand(v.shape) * 1e-4).contiguous()
        for i in range(n):
            h['agents'].append({'id': i, 'params': [k for k in sd if agent_of(k) == i],
                                'optimizer_steps': 3, 'bootstrap': float(np.float32(boot[i])),
                                'consensus_block': ([f'{i}.lstm_layer_c.{p}' for p in LSTM_PARTS]
                                                    if alg == 'macacc' else [])})
            if quantize:
                for p in LSTM_PARTS:
                    k = f'{i}.lstm_layer_c.{p}'
                    tens['draws.' + k] = torch.tensor(rng.random(sd[k].shape), dtype=torch.float64)
        # stepped.* from the reference's plain replay; after.* from numpy
        out = replay(R, h, tens, 'reference')
        for k in sd:
            tens['stepped.' + k] = out['stepped'][k]
            tens['grad.' + k] = out['grads'][k]
        plain_stepped = dict(out['stepped'])
        if not on:  # per-agent clipping, then RMSprop (SPEC 5), in numpy
            for i in range(n):
                ks = [k for k in sd if agent_of(k) == i]
                g = {k: out['grads'][k].double().numpy() for k in ks}
                norm_i = np.sqrt(sum((v ** 2).sum() for v in g.values()))
                scale = min(1.0, 0.5 / (norm_i + 1e-6))
                for k in ks:
                    gk = g[k] * scale
                    sq = 0.99 * tens['opt.' + k].double().numpy() + 0.01 * gk ** 2
                    tens['stepped.' + k] = torch.tensor(sd[k].double().numpy() - 5e-4 * gk / (np.sqrt(sq) + 1e-5),
                                                        dtype=torch.float32)
        after = {k: tens['stepped.' + k].double().numpy() for k in sd}
        if alg == 'consensus':  # the mean: sequential in place (reference) or simultaneous
            old_after = {k: v.copy() for k, v in after.items()}
            src = after if on else old_after
            for i in range(n):
                for p in LSTM_PARTS:
                    k = f'lstm_layers.{i}.{p}'
                    acc = src[k] + sum(src[f'lstm_layers.{j}.{p}'] for j in nb[i])
                    after[k] = acc / (1 + len(nb[i]))
        if alg == 'macacc':  # x_i <- stepped_i + eps sum_j (Q(before_j) - Q(before_i))
            qv = {}
            for i in range(n):
                for kk, p in enumerate(LSTM_PARTS):
                    k = f'{i}.lstm_layer_c.{p}'
                    x = sd[k].double().numpy()
                    if quantize and on:  # the reference's rule and ranges
                        lvl = tens['draws.' + k].numpy() > np.abs(x) / ranges[kk]
                        qv[k] = ranges[kk] * np.sign(x) * lvl
                        tens['sent.' + k] = torch.tensor(qv[k], dtype=torch.float32)
                    elif quantize:  # the paper's: P(level 1) = |x|/r, r = ||x||_inf
                        r = np.abs(x).max()
                        lvl = tens['draws.' + k].numpy() < np.abs(x) / r
                        qv[k] = r * np.sign(x) * lvl
                        tens['sent.' + k] = torch.tensor(qv[k], dtype=torch.float32)
                    else:
                        qv[k] = x
            for i in range(n):
                for p in LSTM_PARTS:
                    k = f'{i}.lstm_layer_c.{p}'
                    after[k] = after[k] + 0.05 * sum(qv[f'{j}.lstm_layer_c.{p}'] - qv[k] for j in nb[i])
        for k in sd:
            tens['after.' + k] = torch.tensor(after[k], dtype=torch.float32)
        label = alg + (f' q={quantize}' if quantize is not None else '') + ('' if on else ' switches-off')
        for corrupt in (False, True):
            d = os.path.join(base, label.replace(' ', '_').replace('=', '') + ('_corrupt' if corrupt else ''),
                             'trace')
            os.makedirs(d, exist_ok=True)
            tt = dict(tens)
            if corrupt:
                k = sorted(sd)[len(sd) // 2]
                tt['after.' + k] = tt['after.' + k] + 1e-4 * agent_scales(tt, list(sd))[agent_of(k)]
            save_file({k: v.contiguous() for k, v in tt.items()}, os.path.join(d, 'update-00000.safetensors'))
            with open(os.path.join(d, 'update-00000.json'), 'w') as f:
                json.dump(h, f)
            res = check_trace(R, argparse.Namespace(**{**vars(args), 'updates': 1}), os.path.dirname(d))
            r = res[0]
            good = (r['ok'] != corrupt) and r.get('returns_rel', 1) < 1e-6
            if not on:  # the plain reference must see the departures
                good &= r['reference_worst'][0] > 1e-4
            log(f'SELF-TEST {label}{" (one tensor moved by 1e-4 of the parameter scale)" if corrupt else ""}: '
                f'{"PASS" if good else "FAIL"} (verdict {"AGREE" if r["ok"] else "DISAGREE"}, '
                f'worst {r["worst"][0]:.3g}, returns rel {r.get("returns_rel"):.3g})')
            ok &= good
    return ok


def dummy_before(R, alg, n, nb, obs_w, n_a):
    """Just enough before.* to size a model (shapes only)."""
    torch = R.torch
    t = {'before.0.lstm_layer.weight_hh': torch.zeros(256, 64), 'before.0.fc_layer.weight': torch.zeros(64, 1)}
    for i in range(n):
        t[f'before.{i}.actor_head.bias'] = torch.zeros(n_a)
    return t


# ---------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--ref-src', required=True, help='extracted reference repository (DongChen06/MACACC)')
    ap.add_argument('--trace', action='append', default=[],
                    help='run directory holding trace/, or a trace directory (repeatable)')
    ap.add_argument('--updates', type=int, default=5, help='check the first K traced updates of each trace')
    ap.add_argument('--tol', type=float, default=1e-5, help='relative tolerance of the verdict')
    ap.add_argument('--verbose', action='store_true', help='print every tensor, not only those over tolerance')
    ap.add_argument('--json', help='write the per-update summary here')
    ap.add_argument('--self-test', action='store_true',
                    help='check synthetic traces made by the reference (plumbing; needs no macacc)')
    args = ap.parse_args()
    if not args.trace and not args.self_test:
        ap.error('give --trace DIR (repeatable) or --self-test')
    if args.updates < 1:
        ap.error('--updates must be at least 1')
    try:
        R = Reference(args.ref_src)
        R.torch.set_num_threads(1)
        if args.self_test:
            ok = self_test(R, args)
            log('SELF-TEST PASSED' if ok else 'SELF-TEST FAILED')
            sys.exit(0 if ok else 1)
        results = []
        for path in args.trace:
            results += check_trace(R, args, path)
    except TraceError as e:
        log(f'error: {e}')
        sys.exit(2)
    log('summary:')
    for r in results:
        log(f'  {r["trace"]} ({r["scenario"]}) {r["algorithm"]}{" q=" + str(r["quantize"]) if r["algorithm"] == "macacc" else ""} '
            f'update {r["update"]}: {"AGREE" if r["ok"] else "DISAGREE"}, worst scaled {r["worst"][0]:.3g} '
            f'({r["worst"][1]}), tensor-relative {r["worst_rel"][0]:.3g}; switches {"on" if r["all_on"] else "off"}'
            + (f'; reference as published {r["reference_worst"][0]:.3g} ({r["reference_worst"][1]}), '
               f'differing in {r["reference_over"]}' if not r['all_on'] else ''))
    roll = [r for r in results if 'values_fw_max' in r]
    if roll:
        log('rollout (a: values from state_fw vs batch.i.values, max|d| at step 0 and overall; '
            'b: carried acting state vs the next update\'s state_fw, max|d|; bootstrap: best fit):')
    for r in roll:
        fit = (r.get('bootstrap_fit') or {}).get('p then v, before(k)')
        log(f'  {r["trace"]} update {r["update"]}: a {r["values_fw_steps"][0]:.3g} / {r["values_fw_max"]:.3g}; '
            f'b {r["fw_carry_ref"]:.3g}' if 'fw_carry_ref' in r else
            f'  {r["trace"]} update {r["update"]}: a {r["values_fw_steps"][0]:.3g} / {r["values_fw_max"]:.3g}; b -',
            end='')
        log(f'; bootstrap {fit:.3g}' if fit is not None else '')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(results, f, indent=1, default=str)
    ok = all(r['ok'] for r in results)
    log('ALL UPDATES AGREE' if ok else 'SOME UPDATES DISAGREE')
    sys.exit(0 if ok else 1)


if __name__ == '__main__':
    main()
