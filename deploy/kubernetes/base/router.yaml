# The Zenoh router: the one process of the run that listens (TLS and passwords, port 7447).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tfd-router
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/component: router
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: router
          image: tfdueling
          command: ["tfd", "router", "--config", "/etc/tfd/config/config.toml",
                    "--set", "network.listen=tls/0.0.0.0:7447"]
          ports:
            - name: zenoh
              containerPort: 7447
          resources:
            requests: {cpu: 250m, memory: 256Mi}
            limits: {memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
            - {name: config, mountPath: /etc/tfd/config, readOnly: true}
      volumes:
        - name: auth
          secret: {secretName: tfd-auth-router, defaultMode: 0400}
        - name: config
          configMap: {name: tfd-config}
---
# Its DNS name, tfd-router.tfd.svc.cluster.local, is the name its certificate holds.
apiVersion: v1
kind: Service
metadata:
  name: tfd-router
spec:
  selector:
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
