# The run as plain Kubernetes objects: `kubectl apply -k deploy/kubernetes/base`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tfd
labels:
  - pairs:
      app.kubernetes.io/name: tfdueling
    includeSelectors: true
resources:
  - ../common
  - router.yaml
  - replay.yaml
  - learner.yaml
  - actors.yaml
  - network-policy.yaml
images:
  - name: tfdueling  # an image with this repository installed (docs/operations.md)
    newTag: 0.1.0
