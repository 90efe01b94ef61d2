"""Every test runs against a fresh machine's site: an empty site file, whatever the test host
has in /etc/aerograsp, so that no test reaches a device or a host a lab configured."""

from __future__ import annotations

import pytest

from companion.config import SITE_ENV


@pytest.fixture(autouse=True, scope="session")
def empty_site_file(tmp_path_factory):
    site = tmp_path_factory.mktemp("site") / "site.toml"
    site.write_text("", encoding="utf-8")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(SITE_ENV, str(site))  # inherited by every process a test starts
        yield site
