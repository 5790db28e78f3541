# U-MVS as one Kubernetes RayJob (KubeRay >= 1.5.1): KubeRay creates the cluster below,
# submits the whole pipeline to it once it is ready, and deletes it after the job ends.
#
#   kubectl apply -f cluster/kuberay/rayjob.yaml
#   kubectl logs -f job/umvs-mvsnet-dtu          # the submitter follows the job's log
#
# The image and the volumes are those of cluster/kuberay/raycluster.yaml (see there: the
# Dockerfile's umvs:<version>-gpu with the repository at /home/ray/umvs; the claim
# umvs-shared at /shared for checkpoints, flow caches and label sets, or an object-store
# URI as `out`).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: umvs-shared
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 500Gi
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: umvs-mvsnet-dtu
spec:
  entrypoint: python -m jobs.pipeline --config jobs/configs/mvsnet_dtu.yaml
  # The submitter (a pod of the same image) packs working_dir and uploads it, as
  # `umvs submit --working-dir` does; a zip's object-store URI (s3://...) works too.
  runtimeEnvYAML: |
    working_dir: /home/ray/umvs
  submissionMode: K8sJobMode
  # Delete the RayCluster (its GPU pods) when the job ends, 5 minutes later (logs stay
  # readable that long).
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 300
  # The paper's 10 + 10 epochs on DTU fit in far less than 3 days on one 4-GPU node.
  activeDeadlineSeconds: 259200
  backoffLimit: 0
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
    headGroupSpec:
      rayStartParams:
        # 0.0.0.0 is intended: inside the pod, so that the head Service (and the
        # submitter) reach the dashboard; nothing outside the cluster can.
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
        maxReplicas: 1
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
                # 4 GPUs of the 2080Ti class per pod: the paper's set-up.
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
              - name: dshm
                emptyDir: {medium: Memory, sizeLimit: 32Gi}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
