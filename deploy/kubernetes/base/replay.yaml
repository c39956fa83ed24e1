# The replay: its log and snapshot on a PersistentVolumeClaim, so a restarted pod keeps every
# acknowledged transition. One replica: a run has one replay.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: tfd-replay
spec:
  serviceName: tfd-replay
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/component: replay
    spec:
      terminationGracePeriodSeconds: 120  # the snapshot on SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: replay
          image: tfdueling
          command: ["tfd", "replay", "--config", "/etc/tfd/config/config.toml"]
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 8Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/tfd}
            - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
            - {name: config, mountPath: /etc/tfd/config, readOnly: true}
      volumes:
        - name: auth
          secret: {secretName: tfd-auth-replay, defaultMode: 0400}
        - name: config
          configMap: {name: tfd-config}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
---
# The StatefulSet's governing Service (headless: the replay listens on nothing).
apiVersion: v1
kind: Service
metadata:
  name: tfd-replay
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/component: replay
