# SLURM sweeps through hydra-submitit-launcher (pip install -e ".[sweeps]"): one array task per job.
#   python train_eval.py -m hydra/launcher=slurm hydra.launcher.partition=PART \
#       experiment=kld experiment.models=null experiment.num_beams=null model=beam,gbp sensor=laser_31,laser_61
# Every key of hydra-submitit-launcher's submitit_slurm (account, qos, gres, constraint,
# additional_parameters, array_parallelism, ...) can be set the same way; the values below are
# starting points, not measurements: size timeout_min and mem_gb to your jobs.
# Threads: threads=auto (the default) gives each job as many torch/Numba threads as the task has
# CPUs: SLURM exports SLURM_CPUS_PER_TASK=cpus_per_task to the job and gbptorch/threads.py caps at
# it (and at the CPUs the task's affinity mask holds). The setup line passes the count on to the
# srun job step, which since Slurm 22.05 no longer inherits --cpus-per-task from sbatch (without
# it the step gets 1 CPU and threads=auto picks 1).
defaults:
  - submitit_slurm
  - _self_

partition: null      # null: the cluster's default partition; set hydra.launcher.partition=NAME
timeout_min: 120     # wall-clock limit per job (minutes)
cpus_per_task: 4     # CPUs per job = torch threads per job (threads=auto)
mem_gb: 16           # memory per job (GB)
nodes: 1
tasks_per_node: 1
setup:
  - 'if [ -n "$SLURM_CPUS_PER_TASK" ]; then export SRUN_CPUS_PER_TASK="$SLURM_CPUS_PER_TASK"; fi'
