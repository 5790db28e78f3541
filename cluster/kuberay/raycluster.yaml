# U-MVS on Kubernetes (KubeRay >= 1.5.1): a long-lived RayCluster with a CPU head and a
# group of 4-GPU worker pods (the paper's 4x 2080Ti set-up is one pod), plus the shared
# volume for checkpoints, flow caches and label sets.
#
#   kubectl apply -f cluster/kuberay/raycluster.yaml
#   kubectl port-forward service/umvs-head-svc 8265:8265
#   kubectl get secret umvs -o jsonpath='{.data.auth_token}' | base64 -d > umvs.token
#   umvs submit --address http://127.0.0.1:8265 --token-file umvs.token \
#       -- python -m jobs.pipeline --config jobs/configs/mvsnet_dtu.yaml
#
# Image: umvs:<version>-gpu, built by the repository's Dockerfile (README.md, "The
# cluster image"): the repository at /home/ray/umvs set up by `bash scripts/bootstrap.sh`
# with TORCH_INDEX_URL set to the CUDA wheel index matching the nodes' driver, and
# /home/ray/umvs/.venv/bin first on PATH. Push it to your registry and name it below
# (REGISTRY/umvs:0.1.0-gpu); tests/test_cluster_manifests.py checks that every image
# here follows the Dockerfile's tag scheme at pyproject.toml's version.
#
# Shared storage: the PersistentVolumeClaim umvs-shared (ReadWriteMany: NFS, EFS,
# Filestore, CephFS ...) is mounted at /shared on every pod, where the pipeline config's
# `out` points (jobs/configs/mvsnet_dtu.yaml: /shared/umvs/...). A pipeline's `out`
# can be an object store instead (--out s3://bucket/run: every output goes there).
# The data set (data: /data/dtu) comes from the read-only claim umvs-data.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: umvs-shared
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 500Gi
  # storageClassName: a class that offers ReadWriteMany in your cluster
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: umvs
  labels:
    app.kubernetes.io/name: umvs
spec:
  rayVersion: "2.61.0"
  # Token authentication: KubeRay makes a Secret named after the cluster holding the
  # token and sets RAY_AUTH_MODE / RAY_AUTH_TOKEN in every Ray container.
  authOptions:
    mode: token
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      # 0.0.0.0 is intended: inside the pod, so that the head Service routes to the
      # dashboard; it is reachable only through that ClusterIP Service (port-forward).
      dashboard-host: "0.0.0.0"
      num-gpus: "0"
      disable-usage-stats: "true"
    template:
      spec:
        containers:
          - name: ray-head
            image: umvs:0.1.0-gpu
            # The MLflow tracking server starts before Ray (KubeRay runs these args, then `&&`
            # its own `ray start`): cluster/tracking_server.py, its SQLite store on the pod's disk
            # (mount a volume at /home/ray/umvs-tracking to keep runs across pod restarts), its
            # artifacts on the shared volume. Every pod reaches it at the head Service's port 5000
            # (MLFLOW_TRACKING_URI below); it has no authentication: nothing outside the cluster
            # can reach it. 0.0.0.0 is intended: inside the pod, so that the head Service routes to it.
            args:
              - >-
                python -m cluster.tracking_server start --host 0.0.0.0 --port 5000 --root /home/ray/umvs-tracking
                --artifact-root /shared/umvs/mlartifacts --allowed-hosts "${UMVS_RAY_CLUSTER}-head-svc*,localhost:*,127.0.0.1:*"
            env:
              # The cluster's tracking server (on the head, port 5000) for every job and worker.
              - name: UMVS_RAY_CLUSTER
                valueFrom: {fieldRef: {fieldPath: "metadata.labels['ray.io/cluster']"}}
              - name: MLFLOW_TRACKING_URI
                value: "http://$(UMVS_RAY_CLUSTER)-head-svc:5000"
            resources:
              limits: {cpu: "8", memory: 32Gi}
              requests: {cpu: "8", memory: 32Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
              - {containerPort: 5000, name: mlflow}
            volumeMounts:
              - {name: shared, mountPath: /shared}
              - {name: data, mountPath: /data, readOnly: true}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: umvs-shared}
          - name: data
            persistentVolumeClaim: {claimName: umvs-data, readOnly: true}
  workerGroupSpecs:
    - groupName: gpu4
      replicas: 1
      minReplicas: 1
      maxReplicas: 2
      rayStartParams:
        disable-usage-stats: "true"
      template:
        spec:
          containers:
            - name: ray-worker
              image: umvs:0.1.0-gpu
              env:
                # The cluster's tracking server (on the head, port 5000) for every job and worker.
                - name: UMVS_RAY_CLUSTER
                  valueFrom: {fieldRef: {fieldPath: "metadata.labels['ray.io/cluster']"}}
                - name: MLFLOW_TRACKING_URI
                  value: "http://$(UMVS_RAY_CLUSTER)-head-svc:5000"
              # 4 GPUs of the 2080Ti class (Turing, 11-16 GB) per pod; Ray reads the
              # GPU count from the nvidia.com/gpu limit.
              resources:
                limits: {cpu: "32", memory: 128Gi, nvidia.com/gpu: 4}
                requests: {cpu: "32", memory: 128Gi, nvidia.com/gpu: 4}
              volumeMounts:
                - {name: shared, mountPath: /shared}
                - {name: data, mountPath: /data, readOnly: true}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: umvs-shared}
            - name: data
              persistentVolumeClaim: {claimName: umvs-data, readOnly: true}
            # Ray's object store lives in shared memory: give it more than Docker's 64 MiB.
            - name: dshm
              emptyDir: {medium: Memory, sizeLimit: 32Gi}
          # Schedule on GPU nodes; adapt to your cluster's labels and taints.
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
