"""The I/O floor: files written atomically, checked reads, verified checkpoints, provenance.

Every layer may use it and it imports no other part of aero_jax: :mod:`.files` (atomic writes of
text, JSON, npz and figures; checked JSON reads; removal of what a killed write left behind),
:mod:`.checkpointer` (numbered, checksum-verified orbax checkpoints), :mod:`.provenance` (the
versions, machine and memory a result records), :mod:`.scalar_log` (training scalars as
``progress.csv`` and TensorBoard events, rebuilt on resume), :mod:`.file_names` (an arm's name
as a file name), :mod:`.references` (a committed ``results/reference/`` study found from any
directory).
"""
