# A one-node Slurm cluster on localhost for the sweep tests
# (tests/sweep_slurm.rs), via scripts/slurm-local.sh: installs Debian's
# slurm-wlm and munge when missing, starts munged, slurmctld and slurmd
# unless a controller already answers, and stops what it started on exit.
# Exports MACACC_SLURM=1 (and SLURM_CONF) once the node is idle.
# shellcheck source=../slurm-local.sh
. scripts/slurm-local.sh
slurm_local_start
if [ "$SLURM_LOCAL_STARTED" = 1 ]; then
  on_exit slurm_local_stop
fi
MACACC_SLURM=1
export MACACC_SLURM
