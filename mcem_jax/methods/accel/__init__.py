"""Accelerations of the EM update: best-rollout selection (``elite``)."""
