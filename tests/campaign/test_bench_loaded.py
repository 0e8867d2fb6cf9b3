"""The loaded benchmark's CPU quotas are fractions of real time: scaled by the campaign's speed."""

from __future__ import annotations

import bench_loaded
import campaign_fly


def test_quotas_scale_with_the_campaigns_speed() -> None:
    assert bench_loaded.SPEED == campaign_fly.SPEED
    for name, share in bench_loaded.QUOTAS.items():
        flag, quota = bench_loaded.SETTINGS[name]
        assert flag == "--companion-cpu-quota"
        assert float(quota) == share * campaign_fly.SPEED
