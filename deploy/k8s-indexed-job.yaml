# A Kubernetes Indexed Job that builds a TPP dataset in 16 parts (one pod per completion index),
# writing to a shared volume; then run `tpp merge /data/out/part-* --out /data/dataset`.
#
#   kubectl apply -f deploy/k8s-indexed-job.yaml
#
# `--part auto` reads JOB_COMPLETION_INDEX (set by Kubernetes for Indexed Jobs) and needs the
# number of parts from --parts: keep it equal to `completions`. A pod that fails is retried
# (backoffLimitPerIndex) and resumes from its last finished shard.
apiVersion: batch/v1
kind: Job
metadata:
  name: tpp-build
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: tpp
          image: registry.example/tpp:latest   # an image with tpp, its ONNX Runtime and your models
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec tpp build
              --images /data/images --captions /data/captions.csv
              --out /data/out/part-$(printf %05d "$JOB_COMPLETION_INDEX")
              --detector /models/detector.toml --lifter /models/lifter.toml
              --part auto --parts 16 --json
          resources:
            requests: { cpu: "8", memory: 8Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: models, mountPath: /models, readOnly: true }
      volumes:
        - name: data
          persistentVolumeClaim: { claimName: tpp-data }
        - name: models
          persistentVolumeClaim: { claimName: tpp-models }
