"""Policy-search algorithms in the ``init`` / ``update(state, key, hparams)`` shape."""
