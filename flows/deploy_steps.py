"""The pull step of prefect.yaml: find the kept checkout on the worker when the flow run starts.

    pull:
      - flows.deploy_steps.kept_checkout:
          id: checkout
      - prefect.deployments.steps.set_working_directory:
          directory: "{{ checkout.directory }}"

`prefect deploy` resolves every ``{{ $VAR }}`` of a pull step from the deploying machine's environment, so
``directory: "{{ $KEPT_REPO }}"`` froze the deployer's path into the deployment, and a worker with its
checkout elsewhere failed. This step runs on the worker (Prefect imports it when the flow run starts, from
the environment the worker runs in, where kept is installed) and returns the folder that Prefect's own
``set_working_directory`` then enters: ``$KEPT_REPO`` on the worker if set, else the checkout of the kept
package the worker imports (``pip install -e .`` of a checkout). Nothing heavy is imported here.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

REPO_ENV = "KEPT_REPO"
MARKERS = ("prefect.yaml", "flows/stage_flow.py")  # what makes a folder a kept checkout


def kept_checkout() -> dict[str, str]:
    """Prefect pull step: ``{"directory": <the kept checkout on this worker>}``.

    Raises:
        ValueError: the folder found is not a kept checkout (one line naming it, where it came from and the fix).
    """
    if raw := os.environ.get(REPO_ENV):
        folder, source = Path(raw).expanduser(), f"${REPO_ENV}"
    else:
        folder, source = Path(__file__).resolve().parents[1], "the installed kept package's folder"
    missing = [m for m in MARKERS if not (folder / m).is_file()]
    if missing:
        raise ValueError(f"kept: {source} on worker {socket.gethostname()} is {folder}, not a kept checkout (no "
                         f"{' or '.join(missing)} there): set {REPO_ENV} on the worker to its kept checkout")
    return {"directory": str(folder.resolve())}
