# At most worker.maxUnavailable worker pods down at once through voluntary disruptions (a
# node drain): the job re-forms with the others (down to its workers.min_count) and resumes.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: {{ include "joyra.fullname" . }}-worker
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  maxUnavailable: {{ .Values.worker.maxUnavailable }}
  selector:
    matchLabels:
      app.kubernetes.io/instance: {{ .Release.Name }}
      app.kubernetes.io/component: worker
{{- if .Values.networkPolicy.enabled }}
---
# Only this release's pods (and networkPolicy.extraFrom) reach the coordinator's endpoint.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "joyra.fullname" . }}-coordinator
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: coordinator
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/instance: {{ .Release.Name }}
      app.kubernetes.io/component: coordinator
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/instance: {{ .Release.Name }}
        {{- with .Values.networkPolicy.extraFrom }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
      ports:
        - port: {{ .Values.coordinator.port }}
          protocol: TCP
---
# Only this release's pods reach the workers' listeners (the ranks' zenoh links).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "joyra.fullname" . }}-worker
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/instance: {{ .Release.Name }}
      app.kubernetes.io/component: worker
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/instance: {{ .Release.Name }}
      ports:
        - port: {{ .Values.worker.port }}
          endPort: {{ add .Values.worker.port (sub (int .Values.worker.ranksPerPod) 1) }}
          protocol: TCP
{{- end }}
