"""Helpers shared by the tests of pitorch.small, pitorch.info, pitorch.online and TiPI's implementations."""

import pitorch.small as small

small_paths = small
