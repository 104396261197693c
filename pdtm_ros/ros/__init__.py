"""The rclpy layer the lab's nodes stand on: the node base and runner, QoS, the operator's safety services,
message checks, the servo messages' CDR, intra-process delivery, publishing."""
