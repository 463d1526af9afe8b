fn main() {
    println!("teleop-client");
}
