"""The defaults of training and evaluation, importable without the kernels: the command's help
shows them before anything is trained."""

#: labelled points a model learns from at most, by default (``--max-points``)
DEFAULT_MAX_POINTS = 2_000_000

#: labelled points each leave-one-cloud-out fit learns from at most, by default (``--loco-max-points``)
DEFAULT_LOCO_MAX_POINTS = 100_000
