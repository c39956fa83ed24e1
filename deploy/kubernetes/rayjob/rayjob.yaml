# A Ray cluster with token auth whose head holds the run folder and the GPU (router, replay and
# learner run there) and whose workers take the actors; the job is `tfd ray up --wait`, which
# lasts as long as the run and stops it as `tfd ray down` does when the job is stopped.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: tfd-run
spec:
  entrypoint: >-
    tfd ray up --run k8s --actors 4 --wait --config /etc/tfd/config/config.toml
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
    headGroupSpec:
      rayStartParams:
        num-cpus: "3"
        num-gpus: "1"
        resources: '"{\"tfd_run_folder\": 1}"'
        dashboard-host: "0.0.0.0"  # the Jobs API KubeRay submits through (token auth on)
        include-log-monitor: "false"  # services log to the run folder (docs/clusters.md)
      template:
        metadata:
          labels:  # by hand: kustomize does not label a custom resource's pod templates
            app.kubernetes.io/name: tfdueling
            app.kubernetes.io/component: ray-head
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 1000
            fsGroup: 1000
          containers:
            - name: ray-head
              image: tfdueling-ray
              env:
                - name: RAY_JOB_STOP_WAIT_TIME_S  # a stopped job's `tfd ray down` takes up to 30 s
                  value: "40"
                - name: RAY_worker_niceness  # the services at the pod's priority, not +15
                  value: "0"
              ports:
                - {name: gcs, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: zenoh, containerPort: 7447}
              resources:
                requests: {cpu: "3", memory: 16Gi}
                limits: {memory: 24Gi, nvidia.com/gpu: 1}
              volumeMounts:
                - {name: runs, mountPath: /var/lib/tfd}
                - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
                - {name: config, mountPath: /etc/tfd/config, readOnly: true}
          volumes:
            - name: runs
              persistentVolumeClaim: {claimName: tfd-ray-runs}
            - name: auth  # the router's, the replay's and the learner's files
              projected:
                defaultMode: 0400
                sources:
                  - secret: {name: tfd-auth-router}
                  - secret: {name: tfd-auth-replay}
                  - secret: {name: tfd-auth-learner}
                  - secret: {name: tfd-auth-actor}
            - name: config
              configMap: {name: tfd-config}
    workerGroupSpecs:
      - groupName: actors
        replicas: 2
        minReplicas: 2
        maxReplicas: 8
        rayStartParams:
          num-cpus: "2"
          include-log-monitor: "false"
        template:
          spec:
            securityContext:
              runAsNonRoot: true
              runAsUser: 1000
              fsGroup: 1000
            containers:
              - name: ray-worker
                image: tfdueling-ray
                env:
                  - name: RAY_worker_niceness  # the services at the pod's priority, not +15
                    value: "0"
                resources:
                  requests: {cpu: "2", memory: 4Gi}
                  limits: {memory: 6Gi}
                volumeMounts:
                  - {name: runs, mountPath: /var/lib/tfd}
                  - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
                  - {name: config, mountPath: /etc/tfd/config, readOnly: true}
            volumes:
              - name: runs  # an actor's spool and logs, as long as the pod
                emptyDir: {}
              - name: auth  # an actor's files only
                secret: {secretName: tfd-auth-actor, defaultMode: 0400}
              - name: config
                configMap: {name: tfd-config}
