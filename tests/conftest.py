"""Every test process caches onboarding templates and parsed meshes in folders of its own, never in
the user's."""

from __future__ import annotations

import pytest

from genflow_cli.coarse.templates import TEMPLATES_ENV
from genflow_cli.io.meshes import MESHES_ENV


@pytest.fixture(autouse=True, scope="session")
def _caches(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(TEMPLATES_ENV, str(tmp_path_factory.mktemp("templates")))
        patch.setenv(MESHES_ENV, str(tmp_path_factory.mktemp("meshes")))
        yield
