"""Suite-wide: graph caches (`workbench.model.runtime.cache_dir`) go to a temporary folder, not
the user's ~/.cache (every small test network would leave its traced graphs there)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _graph_cache_in_a_temporary_folder(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WORKBENCH_CACHE_DIR", str(tmp_path_factory.mktemp("graph-cache")))
        yield
