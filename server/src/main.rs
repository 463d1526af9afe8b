fn main() {
    println!("teleop-server");
}
