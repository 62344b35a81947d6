"""kfac-jax 0.0.8 (the newest on PyPI) against jax >= 0.10: one adapted helper.

jax 0.10 changed ``Primitive.get_bind_params`` to return the bind parameters only (sub-functions
now travel inside them as ``subfuns``), while kfac-jax 0.0.8 still unpacks the old
``(subfuns, params)`` pair in ``tag_graph_matcher.eval_jaxpr_eqn``. This module replaces that
one function with a version that accepts both forms; it changes nothing else and is a no-op for
a kfac-jax that already handles the new form. Import ``kfac_jax`` through :func:`load`.
"""

from __future__ import annotations


def load():
    import jax
    import kfac_jax
    from kfac_jax._src import tag_graph_matcher as tgm

    if getattr(tgm.eval_jaxpr_eqn, "_camappo_compat", False):
        return kfac_jax

    def eval_jaxpr_eqn(eqn, in_values):
        bound = eqn.primitive.get_bind_params(eqn.params)
        if isinstance(bound, tuple):  # jax < 0.10: (subfuns, params)
            subfuns, params = bound
        else:  # jax >= 0.10: the params, sub-functions inside (as jax's own eval_jaxpr binds)
            subfuns, params = (), bound
        with jax.extend.source_info_util.user_context(eqn.source_info.traceback):
            output = eqn.primitive.bind(*subfuns, *in_values, **params)
        return output if isinstance(output, list) else [output]

    eval_jaxpr_eqn._camappo_compat = True
    tgm.eval_jaxpr_eqn = eval_jaxpr_eqn
    return kfac_jax
