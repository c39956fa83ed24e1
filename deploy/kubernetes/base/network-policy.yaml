# Nothing of the run is reachable but the router's port, and only from the run's own pods.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: tfd-router-only
spec:
  podSelector: {}
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector: {}
      ports:
        - protocol: TCP
          port: 7447
