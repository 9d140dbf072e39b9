apiVersion: v2
name: joyra
description: joyra on Kubernetes — a coordinator (zenoh endpoint, job journal) and a worker StatefulSet (rank from the ordinal) training a JoyAI-RA-style VLA policy.
type: application
version: 0.1.0
appVersion: "0.1.0"
keywords: [robotics, vla, training, zenoh, iceoryx2]
