# What both ways of running share: the namespace, the run's configuration and the credentials.
# auth/ is written by `tfd auth init` (docs/operations.md, "On Kubernetes"); it is not
# in the repository. Each role gets a Secret with only its own files.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tfd
resources:
  - namespace.yaml
# fixed names: the RayJob's pod templates (a custom resource) name them, and kustomize rewrites
# generated names only in the objects it knows
generatorOptions:
  disableNameSuffixHash: true
configMapGenerator:
  - name: tfd-config
    files:
      - config.toml
secretGenerator:
  - name: tfd-auth-router
    files:
      - auth/router.json5
      - auth/router.key
      - auth/router.crt
      - auth/ca.crt
      - auth/users.txt
  - name: tfd-auth-replay
    files:
      - auth/replay.json5
  - name: tfd-auth-learner
    files:
      - auth/learner.json5
  - name: tfd-auth-actor
    files:
      - auth/actor.json5
      - auth/observer.json5
