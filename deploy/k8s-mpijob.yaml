# Data-parallel training on Kubernetes with the Kubeflow MPI Operator (kubeflow.org/v2beta1):
# a launcher pod runs `mpirun`, which starts one `tpp train` rank per GPU slot in the workers.
#
#   kubectl apply -f deploy/k8s-mpijob.yaml
#
# The image holds tpp (built with `--features wgpu` against the image's Open MPI), Open MPI and
# sshd (the operator's workers are reached over ssh). /data is a shared volume with the
# dataset, the text encoder and the run folder (rank 0 writes the run; every rank reads the
# data). The global batch (--batch-size) must split over slotsPerWorker × replicas ranks.
# Deleting the job or a node drain sends SIGTERM: the ranks stop together after a checkpoint;
# applying the job again resumes the run.
apiVersion: kubeflow.org/v2beta1
kind: MPIJob
metadata:
  name: tpp-train
spec:
  slotsPerWorker: 8
  runPolicy:
    cleanPodPolicy: Running
    backoffLimit: 3
  mpiImplementation: OpenMPI
  mpiReplicaSpecs:
    Launcher:
      replicas: 1
      template:
        spec:
          containers:
            - name: launcher
              image: registry.example.com/tpp:latest
              command:
                - mpirun
                - -np
                - "32"
                - --bind-to
                - none
                - -x
                - BURN_DEVICE=wgpu
                - tpp
                - train
                - pose
                - --data
                - /data/tpp-dataset
                - --out
                - /data/runs/pose
                - --preset
                - paper
                - --text-encoder
                - /data/models/flan-t5-xxl
                - --batch-size
                - "2048"
                - --json
              resources:
                limits:
                  cpu: "1"
                  memory: 2Gi
    Worker:
      replicas: 4
      template:
        spec:
          terminationGracePeriodSeconds: 600
          containers:
            - name: worker
              image: registry.example.com/tpp:latest
              resources:
                limits:
                  nvidia.com/gpu: 8
                  memory: 900Gi
              volumeMounts:
                - name: data
                  mountPath: /data
          volumes:
            - name: data
              persistentVolumeClaim:
                claimName: tpp-shared
