# The run as plain Kubernetes objects: `kubectl apply -k deploy/kubernetes/base`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tfd
commonLabels:  # on every object and every selector
  app.kubernetes.io/name: tfdueling
bases:  # `bases`, `commonLabels`: what the kustomize of kubectl 1.20 (Debian 12) reads too
  - ../common
resources:
  - router.yaml
  - replay.yaml
  - learner.yaml
  - actors.yaml
  - network-policy.yaml
images:
  - name: tfdueling  # an image with this repository installed (docs/operations.md)
    newTag: 0.1.0
