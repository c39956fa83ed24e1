# The router under Ray listens on the head pod's address; this Service gives it the DNS name
# its certificate holds (tfd-router.tfd.svc.cluster.local), set as ray.router_host.
apiVersion: v1
kind: Service
metadata:
  name: tfd-router
spec:
  selector:
    app.kubernetes.io/component: ray-head
  ports:
    - name: zenoh
      port: 7447
      targetPort: 7447
---
# The run folder on the head (ray.run_folder_resource): the replay's log and snapshot and the
# learner's checkpoints outlive a restart of the head pod.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tfd-ray-runs
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
