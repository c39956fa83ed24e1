"""tfdueling on a Slurm cluster: one heterogeneous batch job per run.

- :mod:`services.slurm.script`: the batch script ``tfd slurm script`` prints (pure);
- :mod:`services.slurm.restart`: when a task's process is started again (pure rules);
- :mod:`services.slurm.job`: ``tfd slurm job``, the batch step on the head node: credentials,
  the resolved configuration, the head's services, the actors' ``srun`` and the ordered stop;
- :mod:`services.slurm.task`: ``tfd slurm actor``, one actor task kept running inside the job;
- :mod:`services.slurm.command`: the ``tfd slurm`` command line.

See docs/operations.md, "On a Slurm cluster".
"""
