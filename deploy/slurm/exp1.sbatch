#!/bin/bash
# Run 'exp1' of tfdueling as one heterogeneous job (`tfd slurm script`).
#SBATCH --job-name=tfd-exp1
#SBATCH --time=24:00:00
#SBATCH --requeue                                  # preempted or requeued: start again and resume
#SBATCH --signal=B:TERM@180                        # SIGTERM before the time limit: clean stop
#SBATCH --open-mode=append                         # a requeued job appends to its logs
#SBATCH --output=/shared/tfd/exp1/logs/job-%j.out  # the batch step's log
#SBATCH --nodes=1 --ntasks=1 --cpus-per-task=8     # the head node
#SBATCH --gres=gpu:1                               # the learner's GPU (learner.device=cuda)
#SBATCH --partition=gpu
#SBATCH hetjob                                     # component 1 follows
#SBATCH --nodes=4 --ntasks=16 --cpus-per-task=2    # the actors, spread over nodes
#SBATCH --partition=cpu

# The batch step runs on component 0's node: it writes the credentials and the configuration
# into /shared/tfd/exp1, starts the router, the replay and the learner, then `srun
# --het-group=1` with one `tfd actor --id auto` per task (each started again up to 5 times
# if it dies). On SIGTERM it stops the actors first (they deliver or spool their chunks),
# then the learner (its checkpoint) and the replay (its snapshot).
exec /shared/tfd/tfdueling/.venv/bin/python -m services.cli slurm job --run exp1 --actors 16 --shared /shared/tfd --retries 5 --port 0 --gpu --preset paper-4
