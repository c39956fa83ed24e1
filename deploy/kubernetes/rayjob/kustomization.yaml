# The run as one KubeRay RayJob running `tfd ray up`: `kubectl apply -k deploy/kubernetes/rayjob`
# (needs the KubeRay operator). The router runs on the Ray head, reached through tfd-router.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tfd
commonLabels:  # on every object and every selector
  app.kubernetes.io/name: tfdueling
bases:  # `bases`, `commonLabels`: what the kustomize of kubectl 1.20 (Debian 12) reads too
  - ../common
resources:
  - rayjob.yaml
  - router-service.yaml
images:
  - name: tfdueling-ray  # the Ray image with this repository and its [ray] extra installed
    newTag: 0.1.0
