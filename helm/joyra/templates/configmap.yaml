# The job the chart submits, mounted at /etc/joyra/job/job.toml. The spec is a template:
# `{{ "{{" }} include "joyra.worldSize" . {{ "}}" }}` is worker.pods × worker.ranksPerPod.
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "joyra.fullname" . }}-job
  labels:
    {{- include "joyra.labels" . | nindent 4 }}
data:
  job.toml: |
    {{- tpl .Values.job.spec . | nindent 4 }}
