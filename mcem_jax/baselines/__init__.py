"""The comparison methods (issue 8): likelihood-ratio policy gradients, finite differences and
the cross-entropy method, in the engine's ``init`` / ``update(state, key, hparams)`` shape."""
