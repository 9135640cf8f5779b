"""The pure numeric core: causal filters, OAS covariance, tangent-space map.

Nothing here imports the rest of the package; each module has a batch and a
streaming form of the same computation.  For a caller that runs one chunk length over
and over (the fused steady-state step of :mod:`edge.features.fused`), the streaming forms
also offer their steps with every lookup done once:
:meth:`~edge.core.filters.FilterBank.block_step`,
:meth:`~edge.core.covariance.BlockCovariance.next_block_ends_window`,
:meth:`~edge.core.covariance.BlockCovariance.push_block`,
:attr:`~edge.core.covariance.BlockCovariance.window_covariance` and
:attr:`~edge.core.tangent.TangentMap.apply`; callers use these, never the private members.
"""
