"""Tests of egopressure.tracking (and the synthetic IR rig they share with the sync tests)."""
