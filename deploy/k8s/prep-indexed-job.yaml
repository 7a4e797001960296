# A Kubernetes Indexed Job of `prep` workers over one sealed plan (documented, not run in CI).
#
#   prep plan --dataset libero --source /data/libero_spatial --weights /models --out /shared/out/spatial
#   kubectl apply -f deploy/k8s/prep-indexed-job.yaml     # after setting the image, the volume and N below
#   kubectl wait --for=condition=complete job/deltavla-prep --timeout=24h
#   prep merge --plan /shared/out/spatial/plan.json
#
# Each pod gets JOB_COMPLETION_INDEX (0 … completions-1) from Kubernetes; `--workers` must equal
# `completions`, so that pod i computes the shards s with s mod N = i. A pod that fails is restarted
# (backoffLimitPerIndex, Kubernetes 1.29+) and skips the shards it already committed. The output directory must be a
# volume every pod mounts read-write (ReadWriteMany). One GPU per pod: the pod sees only its own GPU, so
# the default adapter choice is right.
#
# Without a shared volume, put the output in object storage: `prep plan … --out s3://bucket/spatial`,
# `--plan s3://bucket/spatial/plan.json` below, AWS_* credentials from a Secret (envFrom), and
# DELTAVLA_STAGING on an emptyDir (the pod's scratch: shards are uploaded as they finish).
apiVersion: batch/v1
kind: Job
metadata:
  name: deltavla-prep
spec:
  completionMode: Indexed
  completions: 16          # N: the number of workers
  parallelism: 16
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: prep
          image: REGISTRY/deltavla:latest        # an image with the `prep` binary
          command: ["prep", "run", "--plan", "/shared/out/spatial/plan.json", "--workers", "16"]
          resources:
            limits:
              nvidia.com/gpu: 1
              cpu: "8"
              memory: 32Gi
          volumeMounts:
            - name: shared
              mountPath: /shared
      volumes:
        - name: shared
          persistentVolumeClaim:
            claimName: deltavla-shared        # ReadWriteMany, holding the plan, the sources and the output
