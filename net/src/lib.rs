//! teleop-net: the wire side shared by the server and the client.
