"""Experiments run by ``train_eval.py``: each is ``run(grid, sensor, output_dir, seed, device, **settings)``
whose settings and their defaults are a structured config (:mod:`~gbptorch.experiments.configs`,
``experiment=<name>`` in Hydra's ConfigStore); each writes ``results.json``, a CSV and PNG plots.

- :mod:`~gbptorch.experiments.compare`: the default job: uniform / beam / likelihood field / GBP,
  tracking and a small KL-D study on the office map;
- :mod:`~gbptorch.experiments.simulate`: scans at random poses;
- :mod:`~gbptorch.experiments.kld`: KL-D of the pose posterior on a cell grid (paper Fig. 6);
- :mod:`~gbptorch.experiments.tracking`: MCL tracking error vs iteration (Fig. 5a,b);
- :mod:`~gbptorch.experiments.global_localization`: success rate vs particles (Fig. 5c);
- :mod:`~gbptorch.experiments.timing`: seconds per filter iteration vs particles (Fig. 4);
- :mod:`~gbptorch.experiments.replay`: any model and filter along a recorded log (CARMEN or ROS bag)
  on a map: trajectory, per-step ESS and re-initialisations, error against ground truth.

Shared pieces (model/filter construction from configs, resumable results) are in
:mod:`~gbptorch.experiments.common`.
"""
