# kubectl apply -k deploy/k8s (after building and pushing the image, and creating the
# Secret stacklsh-api: see gateway.yaml and deploy/README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: stacklsh
resources:
  - namespace.yaml
  - router.yaml
  - learners.yaml
  - trainlog.yaml
  - hashers.yaml
  - gateway.yaml
  - prometheus.yaml
  - survey.yaml
images:
  - name: stacklsh
    newName: stacklsh
    newTag: 0.1.0
