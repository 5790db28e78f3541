"""Where U-MVS runs when one machine is not enough: cluster definitions, a local
multi-node cluster for development, and job submission.

- ``launcher/umvs-gpu.yaml``: Ray cluster launcher (``ray up``) — a CPU head plus worker
  nodes of 4 GPUs of the 2080Ti class (the paper's set-up), set up by the project's own
  ``scripts/bootstrap.sh``.
- ``kuberay/raycluster.yaml``, ``kuberay/rayjob.yaml``: the same on Kubernetes
  (KubeRay), with a shared volume for checkpoints and label sets.
- :mod:`cluster.local`: a head and a worker node on this machine; its command line
  :mod:`cluster.local_cli` (``python -m cluster.local up|status|down``, ``umvs cluster``).
- :mod:`cluster.submit`: send a job to a cluster's Jobs API and follow its log
  (``python -m cluster.submit --address … -- COMMAND``).
- :mod:`cluster.address`: resolve and check a cluster address quickly; find the auth
  token.

Token authentication stays on everywhere. Importing this package imports nothing of Ray.
"""
