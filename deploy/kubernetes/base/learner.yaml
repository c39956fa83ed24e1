# The learner on one GPU; its checkpoints and records on a claim of their own, so a restarted
# pod resumes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tfd-learner
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tfd-learner
spec:
  replicas: 1
  strategy:
    type: Recreate  # one learner at a time on its claim
  selector:
    matchLabels:
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/component: learner
    spec:
      terminationGracePeriodSeconds: 60  # the checkpoint on SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: learner
          image: tfdueling
          command: ["tfd", "learner", "--config", "/etc/tfd/config/config.toml"]
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {memory: 16Gi, nvidia.com/gpu: 1}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/tfd}
            - {name: tmp, mountPath: /tmp}
            - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
            - {name: config, mountPath: /etc/tfd/config, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: tfd-learner}
        - name: tmp
          emptyDir: {}
        - name: auth
          secret: {secretName: tfd-auth-learner, defaultMode: 0400}
        - name: config
          configMap: {name: tfd-config}
