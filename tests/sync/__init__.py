"""Tests of egopressure.sync."""
