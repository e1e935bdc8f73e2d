"""Export a trained policy to where it is deployed: ONNX, C99, npz with a JSON description.

``python -m aero_jax.export DIR --arm A --seed S --format onnx|c|npz --out F`` (:mod:`.cli`);
in Python :func:`aero_jax.export.formats.write` on a
:class:`~aero_jax.learner.policy_files.LoadedPolicy`. Every format holds the whole deployed
map from the raw observation to the clipped voltage (observation scaling, the actor's tanh MLP,
action unscaling, clip), the same function as ``LoadedPolicy.act``; ``docs/export.md`` shows
how each is used. Sits above the learner (reads its policy files); imports no study or device
code. The ``onnx`` package is needed for the ONNX format only (``pip install 'aero_jax[export]'``).
"""
