"""Every test process caches onboarding templates in a folder of its own, never in the user's."""

from __future__ import annotations

import pytest

from genflow_cli.coarse.templates import TEMPLATES_ENV


@pytest.fixture(autouse=True, scope="session")
def _template_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(TEMPLATES_ENV, str(tmp_path_factory.mktemp("templates")))
        yield
