"""CI: run the tests that use the ``read_only_dir`` fixture; fail where one skips or none runs.

.ci/run starts this without root's override of file permissions (setpriv drops CAP_DAC_OVERRIDE
and CAP_DAC_READ_SEARCH), so a 0o555 directory refuses writes as it does for any user, and the
tests that skip as root (tests/reliability/conftest.py) have to run. Arguments go to pytest.
"""

from __future__ import annotations

import sys

import pytest

FIXTURE = "read_only_dir"


class PermissionTests:
    """Keeps only the tests using :data:`FIXTURE`; counts the ones that ran and that skipped."""

    def __init__(self) -> None:
        self.ran = 0
        self.skipped: list[str] = []

    def pytest_collection_modifyitems(self, config, items) -> None:
        items[:] = [i for i in items if FIXTURE in getattr(i, "fixturenames", ())]

    def pytest_runtest_logreport(self, report) -> None:
        if report.skipped:
            self.skipped.append(f"{report.nodeid}: {report.longrepr}")
        elif report.when == "call":
            self.ran += 1


def main(args: list[str]) -> int:
    plugin = PermissionTests()
    rc = int(pytest.main(["-p", "no:cacheprovider", "-q", *args], plugins=[plugin]))
    if plugin.skipped:
        print("ci: error: permission tests skipped here:", *plugin.skipped, sep="\n  ")
        return 1
    if rc == 0 and plugin.ran == 0:
        print(f"ci: error: no test uses the {FIXTURE} fixture any more")
        return 1
    print(f"ci: {plugin.ran} permission tests ran without root's permission override")
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
