"""Robustness benchmark: every model of a sweep under test-time corruptions (``bevbench robustness``).

* :mod:`~bevbench.robustness.catalogue`: the corruptions, their groups and three severities, the planning of
  per-model instances (camera variants, not-applicable cases).
* :mod:`~bevbench.robustness.ops`: how each corruption changes the input (albumentations image filters in the
  loader workers, sensor failures and calibration errors on one model's batch).
* :mod:`~bevbench.robustness.cache`: per-image backbone feature reuse for any network with ``encode_images``
  (the CVT, lift).
* :mod:`~bevbench.robustness.channels`: each model's own ``bev.channels`` (their union loaded once, checked
  against the dataset's ``bev_channels``).
* :mod:`~bevbench.robustness.engine`: ``--engine`` / ``--encoder-batch``: what runs the per-image encoders.
* :mod:`~bevbench.robustness.device`: ``--accelerator`` / ``--precision``: where the forwards run (CPU or CUDA) and
  in which arithmetic.
* :mod:`~bevbench.robustness.evaluate`: evaluates loaded models pass by pass (probing, planning, each model's image
  normalisation, the IoUs).
* :mod:`~bevbench.robustness.parallel`: ``--devices N``, each pass's batches split over N CPU processes or N GPUs
  (Fabric ddp_spawn), the IoU counts summed over them.
* :mod:`~bevbench.robustness.attention`: the CVT's first-scale attention over the cameras an instance leaves
  unchanged, computed once per batch (CPU).
* :mod:`~bevbench.robustness.runner`: ``bevbench robustness``: loads the sweep's models once, evaluates them here or
  in parallel, writes the outputs.
* :mod:`~bevbench.robustness.gain`: the share of the vision gain (clean - blind IoU) each corruption keeps.
* :mod:`~bevbench.robustness.figures`: the severity figures.
* :mod:`~bevbench.robustness.outputs`: tables, figures, JSON, MLflow metrics; the section of ``report.md`` is
  :mod:`bevbench.report.robustness` (the report reads it too).

See docs/robustness.md.
"""
